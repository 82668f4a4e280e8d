"""onnxruntime and torch on the inputs tract was timed on; prints the table of docs/benchmarks.md.

    python -m deeptrack_train.bench --inputs /tmp/bench_inputs.bin --tract /tmp/tract.jsonl
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from .export import run_torch
from .interface import IFACE


def read_inputs(path: Path):
    raw = path.read_bytes()
    n = int(np.frombuffer(raw[:4], "<u4")[0])
    a = np.frombuffer(raw[4:], "<f4")
    h, s = IFACE.hist_len, IFACE.n_slots
    k1, k2 = n * h * 2, n * s * h * 2
    ego = a[:k1].reshape(n, h, 2).copy()
    nbr = a[k1:k1 + k2].reshape(n, s, h, 2).copy()
    mask = a[k1 + k2:k1 + k2 + n * s].reshape(n, s).copy()
    return ego, nbr, mask


def median(budget: float, f) -> float:
    f()
    times, start = [], time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < budget and len(times) < 500):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main(argv=None) -> None:
    import onnxruntime as ort

    from .train import load_ckpt

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--inputs", type=Path, default=Path("/tmp/bench_inputs.bin"))
    p.add_argument("--tract", type=Path, default=Path("/tmp/tract.jsonl"))
    p.add_argument("--onnx", type=Path, default=Path("models/deeptrack.onnx"))
    p.add_argument("--ckpt", type=Path, default=Path("training/runs/deeptrack/best.pt"))
    p.add_argument("--seconds", type=float, default=2.0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    ego, nbr, mask = read_inputs(a.inputs)
    rows = [json.loads(x) for x in a.tract.read_text().splitlines() if x.strip()]
    tract = {(r["engine"], r["batch"]): r["us_per_vehicle"] for r in rows if r["kind"] == "infer"}
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    dense = ort.InferenceSession(str(a.onnx), so, providers=["CPUExecutionProvider"])
    stem = a.onnx.with_suffix("")
    parts = {k: ort.InferenceSession(f"{stem}.{k}.onnx", so, providers=["CPUExecutionProvider"])
             for k in ("ego_encoder", "nbr_encoder", "head")}  # fmt: skip

    def ort_split(e, n, m):
        enc = parts["ego_encoder"].run(None, {"hist": e})[0]
        b, s = np.nonzero(m)
        grid = np.zeros((len(e), IFACE.n_slots, enc.shape[1]), np.float32)
        if len(b):
            grid[b, s] = parts["nbr_encoder"].run(None, {"hist": np.ascontiguousarray(n[b, s])})[0]
        return parts["head"].run(None, {"ego_enc": enc, "grid": grid, "mask": m})[0]

    model = load_ckpt(a.ckpt)[0] if a.ckpt.exists() else None
    batches = sorted({b for (_, b) in tract})
    print(f"machine: {platform.processor() or platform.machine()}, one thread each; "
          f"occupied slots per vehicle {rows[0].get('occupied_slots_per_vehicle')}\n")  # fmt: skip
    print("| batch | tract dense | tract split | onnxruntime dense | onnxruntime split | torch dense | tract split / ort split | tract dense / ort dense |")  # noqa: E501
    print("|---|---|---|---|---|---|---|---|")
    for b in batches:
        e, n, m = ego[:b], nbr[:b], mask[:b]
        feed = {"ego_hist": e, "nbr_hist": n, "nbr_mask": m}
        o_d = median(a.seconds, lambda feed=feed: dense.run(None, feed)) * 1e6 / b
        o_s = median(a.seconds, lambda x=(e, n, m): ort_split(*x)) * 1e6 / b
        t_d = float("nan")
        if model is not None:
            t_d = median(a.seconds, lambda x=(e, n, m): run_torch(model, *x)) * 1e6 / b
        td, ts = tract[("tract_dense", b)], tract[("tract_split", b)]
        print(f"| {b} | {td:.0f} µs | {ts:.0f} µs | {o_d:.0f} µs | {o_s:.0f} µs | {t_d:.0f} µs | "
              f"{ts / o_s:.2f}x | {td / o_d:.2f}x |")  # fmt: skip
    print("\n| vehicles | graph | predicted | full tick p50 | of which resample + grid |")
    print("|---|---|---|---|---|")
    for r in rows:
        if r["kind"] == "tick":
            print(f"| {r['vehicles']} | {r['graph']} | {r['predicted']} | {r['tick_ms']:.1f} ms | "
                  f"{r['resample_grid_ms']:.2f} ms |")  # fmt: skip


if __name__ == "__main__":
    main()
