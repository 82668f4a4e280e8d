"""onnxruntime and torch on the inputs tract was timed on; prints the tables of docs/benchmarks.md.

    python -m deeptrack_train.bench --inputs /tmp/bench_inputs.bin --tract /tmp/tract.jsonl

`--tract` holds the lines of examples/bench_infer.rs (the floor, model inference per vehicle, ticks)
and of examples/time_graph.rs --json (one graph per batch size, on inputs regenerated here the same
way). Every per-vehicle figure is also given as a multiple of the floor bench_infer measured in the
same run (the graphs' multiply-adds per vehicle at this core's best single-thread product rate).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from .export import load_parts_ort, nbr_rows, run_parts, run_torch
from .interface import IFACE


def read_inputs(path: Path):
    raw = path.read_bytes()
    n = int(np.frombuffer(raw[:4], "<u4")[0])
    h, s = IFACE.hist_len, IFACE.n_slots
    k1, k2, k3 = n * h * 2, n * s * h * 2, n * s
    a = np.frombuffer(raw[4:4 + 4 * (k1 + k2 + k3)], "<f4")
    ego = a[:k1].reshape(n, h, 2).copy()
    nbr = a[k1:k1 + k2].reshape(n, s, h, 2).copy()
    mask = a[k1 + k2:k1 + k2 + k3].reshape(n, s).copy()
    src = np.frombuffer(raw[4 + 4 * (k1 + k2 + k3):], "<i4").reshape(n, s).copy()
    return ego, nbr, mask, src


def graph_inputs(sess, batch: int) -> dict:
    """The inputs examples/time_graph.rs feeds a graph: element k = ((k * 7919) % 1000) / 500 - 1."""
    feed = {}
    for i in sess.get_inputs():
        shape = [batch if not isinstance(d, int) else d for d in i.shape]
        k = np.arange(int(np.prod(shape)), dtype=np.int64)
        feed[i.name] = (((k * 7919) % 1000) / 500.0 - 1.0).astype(np.float32).reshape(shape)
    return feed


def median(budget: float, f) -> float:
    f()
    times, start = [], time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < budget and len(times) < 500):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def print_floor(floor: dict) -> float:
    """The floor bench_infer measured: multiply-adds per vehicle by graph and stage, and the products
    timed on this core; returns microseconds per vehicle at the best rate."""
    print(f"floor: {floor['macs_per_vehicle'] / 1e3:.0f} k multiply-adds per vehicle "
          f"(one row of each graph), at the best product rate measured here ({floor['best_gmacs']:.1f} G/s): "
          f"{floor['floor_us_per_vehicle']:.2f} µs per vehicle\n")  # fmt: skip
    print("| graph | stage | multiply-adds per row |")
    print("|---|---|---|")
    for graph, stages in floor["graphs"].items():
        for stage, n in stages.items():
            print(f"| {graph} | {stage} | {n:,.0f} |")
    print("\n| product [m, k] x [k, n] | engine | G multiply-adds/s |")
    print("|---|---|---|")
    for p in floor["products"]:
        print(f"| [{p['m']}, {p['k']}] x [{p['k']}, {p['n']}] | {p['engine']} | {p['gmacs']:.1f} |")
    print()
    return floor["floor_us_per_vehicle"]


def print_graphs(graphs: list, so, seconds: float) -> None:
    """Each graph per batch: every engine time_graph timed on it (tract; with `--engine daemon` also
    the daemon's engine, Rust where it serves that graph in Rust), onnxruntime on the same inputs."""
    import onnxruntime as ort

    ort_us = {}
    print("| graph | batch | engine | per row | onnxruntime per row | engine / onnxruntime |")
    print("|---|---|---|---|---|---|")
    for r in graphs:
        key = (r["graph"], r["batch"])
        if key not in ort_us:
            sess = ort.InferenceSession(r["graph"], so, providers=["CPUExecutionProvider"])
            feed = graph_inputs(sess, r["batch"])
            ort_us[key] = median(seconds, lambda sess=sess, feed=feed: sess.run(None, feed)) * 1e6
        o, t = ort_us[key], r["us_per_run"]
        label = f"{Path(r['graph']).parent.name}/{Path(r['graph']).name}"
        print(f"| {label} | {r['batch']} | {r.get('engine', 'tract')} | {t / r['batch']:.1f} µs | "
              f"{o / r['batch']:.1f} µs | {t / o:.2f}x |")  # fmt: skip
    print()


def main(argv=None) -> None:
    import onnxruntime as ort

    from .recover import recover
    from .train import load_ckpt

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--inputs", type=Path, default=Path("/tmp/bench_inputs.bin"))
    p.add_argument("--tract", type=Path, default=Path("/tmp/tract.jsonl"))
    p.add_argument("--onnx", type=Path, default=Path("models/deeptrack.onnx"))
    p.add_argument("--ckpt", type=Path, default=Path("training/runs/deeptrack/best.pt"))
    p.add_argument("--seconds", type=float, default=2.0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    ego, nbr, mask, src = read_inputs(a.inputs)
    rows = [json.loads(x) for x in a.tract.read_text().splitlines() if x.strip()]
    tract = {(r["engine"], r["batch"]): r["us_per_vehicle"] for r in rows if r["kind"] == "infer"}
    graphs = [r for r in rows if r["kind"] == "graph"]
    floor = next((r for r in rows if r["kind"] == "floor"), None)
    meta = next((r for r in rows if r["kind"] == "meta"), {})
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    dense = ort.InferenceSession(str(a.onnx), so, providers=["CPUExecutionProvider"])
    parts = load_parts_ort(a.onnx)
    own = [i.name for i in parts["head"].get_inputs()][-1] == "nbr_offset"

    def ort_split(e, n, m, sr):
        return run_parts(parts, e, n, m, sr)

    if a.ckpt.exists():
        model, torch_note = load_ckpt(a.ckpt)[0], f"torch: the checkpoint {a.ckpt}"
    else:  # the checkpoint is not in the repo: the same model, recovered from the shipped graphs
        model = recover(a.onnx)[0]
        torch_note = f"torch: {a.ckpt} is absent, so the model recovered from {a.onnx} (recover.py)"
    batches = sorted({b for (_, b) in tract})
    print(f"machine: {platform.processor() or platform.machine()}, one thread each; "
          f"occupied slots per vehicle {meta.get('occupied_slots_per_vehicle')}; "
          f"neighbour frame {'own (scene-level)' if own else 'ego'}; {torch_note}\n")  # fmt: skip
    floor_us = print_floor(floor) if floor else float("nan")
    if graphs:
        print_graphs(graphs, so, a.seconds)
    e, n, m = ego[:64], nbr[:64], mask[:64]
    check = np.abs(ort_split(e, n, m, src[:64]) - dense.run(None, {"ego_hist": e, "nbr_hist": n, "nbr_mask": m})[0])
    print(f"(onnxruntime split path vs dense graph on these inputs: max |diff| {check.max():.1e})\n")
    print("| batch | tract dense | tract split | onnxruntime dense | onnxruntime split | torch dense | tract split / ort split | tract dense / ort dense | tract split / floor | ort split / floor | neighbour rows a vehicle |")  # noqa: E501
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for b in batches:
        e, n, m = ego[:b], nbr[:b], mask[:b]
        feed = {"ego_hist": e, "nbr_hist": n, "nbr_mask": m}
        o_d = median(a.seconds, lambda feed=feed: dense.run(None, feed)) * 1e6 / b
        o_s = median(a.seconds, lambda x=(e, n, m, src[:b]): ort_split(*x)) * 1e6 / b
        t_d = median(a.seconds, lambda x=(e, n, m): run_torch(model, *x)) * 1e6 / b
        td, ts = tract[("tract_dense", b)], tract[("tract_split", b)]
        per_vehicle = len(nbr_rows(e, n, m, own, src[:b])[0]) / b  # what the neighbour encoder runs
        print(f"| {b} | {td:.0f} µs | {ts:.0f} µs | {o_d:.0f} µs | {o_s:.0f} µs | {t_d:.0f} µs | "
              f"{ts / o_s:.2f}x | {td / o_d:.2f}x | {ts / floor_us:.1f}x | {o_s / floor_us:.1f}x | "
              f"{per_vehicle:.2f} |")  # fmt: skip
    print("\n| vehicles | occupied slots per vehicle | graph | predicted | full tick p50 | of which resample + grid |"
          " of which inference | tick / floor | inference / floor |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["kind"] == "tick":
            print(f"| {r['vehicles']} | {r.get('occupied_slots_per_vehicle', float('nan')):.1f} | {r['graph']} | "
                  f"{r['predicted']} | {r['tick_ms']:.1f} ms | {r['resample_grid_ms']:.2f} ms | "
                  f"{r.get('inference_ms', float('nan')):.1f} ms | {r.get('tick_x_floor', float('nan')):.1f}x | "
                  f"{r.get('inference_x_floor', float('nan')):.1f}x |")  # fmt: skip
    beside = [r for r in rows if r["kind"] == "tick_beside"]
    if beside:
        print(f"\nBeside {beside[0]['beside']}, alternately:\n")
        print("| vehicles | tick | tick beside | ratio | inference | inference beside | ratio |")
        print("|---|---|---|---|---|---|---|")
        for r in beside:
            print(f"| {r['vehicles']} | {r['tick_ms']:.1f} ms | {r['beside_tick_ms']:.1f} ms | {r['tick_ratio']:.3f} |"
                  f" {r['inference_ms']:.1f} ms | {r['beside_inference_ms']:.1f} ms |"
                  f" {r['inference_ratio']:.3f} |")  # fmt: skip


if __name__ == "__main__":
    main()
