"""ONNX export of the dense DeepTrack form and its split graphs, interface in metadata_props, plus
test vectors.

    python -m deeptrack_train.export --ckpt training/runs/deeptrack/best.pt --out models/deeptrack.onnx

The graphs are the serving forms of `fast.py` (BatchNorm folded, channels-last products, decoder input
projected once) unless `--form reference`, which exports model.py's modules as they are (for
comparisons); both compute the same function.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import torch

from .data import Samples, to_dense
from .interface import IFACE

INPUTS = ["ego_hist", "nbr_hist", "nbr_mask"]
OUTPUT = "pred"


def data_hash(desc: dict) -> str:
    """sha256 of the canonical JSON description of the training data."""
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()


def metadata(model_version: str, data_desc: dict, extra: dict | None = None) -> dict[str, str]:
    md = IFACE.metadata()
    md.update({
        "model_version": model_version,
        "inputs": ",".join(INPUTS),
        "outputs": OUTPUT,
        "ego_hist_shape": f"[B,{IFACE.hist_len},2]",
        "nbr_hist_shape": f"[B,{IFACE.n_slots},{IFACE.hist_len},2]",
        "nbr_mask_shape": f"[B,{IFACE.n_slots}]",
        "pred_shape": f"[B,{IFACE.fut_len},5]",
        "pred_fields": "mu_x,mu_y,sigma_x,sigma_y,rho",
        "units": "m",
        "frame": "x lateral from the left road edge (to the right), y along travel; relative to ego at t0",
        "slot_order": "slot = lane_offset*13 + cell; lane_offset 0 left, 1 same, 2 right; cell 0 = -90 ft",
        "position_reference": "front bumper",
        "lane_numbering": "1 = leftmost",
        "training_data_sha256": data_hash(data_desc),
        "training_data": json.dumps(data_desc, sort_keys=True),
    })  # fmt: skip
    if extra:
        md.update({k: str(v) for k, v in extra.items()})
    return md


def refuse_noise_input(model) -> None:
    """The noise input (`DeepTrackConfig.noise_input`) is a trial in Python only: the daemon's Rust
    encoders and the interface do not carry it, so its graphs are refused rather than exported."""
    if getattr(model, "noise", False):
        raise ValueError("a model with the noise input is a Python-only trial: not exportable (models/README.md)")


def serving(model, form: str):
    """The module exported for `form`: "fast" (fast.py's serving forms) or "reference" (as trained)."""
    refuse_noise_input(model)
    if form == "reference":
        return model
    if form == "fast":
        from .fast import FastModel

        return FastModel(model).eval()
    raise ValueError(f"unknown form {form!r}")


def export_onnx(model, path: Path, md: dict[str, str], opset: int = 17, form: str = "fast") -> None:
    model.eval()
    model = serving(model, form)
    B = 2
    ex = (torch.zeros(B, IFACE.hist_len, 2), torch.zeros(B, IFACE.n_slots, IFACE.hist_len, 2),
          torch.ones(B, IFACE.n_slots))  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model, ex, str(path), input_names=INPUTS, output_names=[OUTPUT], opset_version=opset,
        dynamic_axes={n: {0: "B"} for n in INPUTS + [OUTPUT]}, dynamo=False,
    )  # fmt: skip
    m = onnx.load(str(path))
    del m.metadata_props[:]
    for k, v in md.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, str(path))


class _Encoder(torch.nn.Module):
    def __init__(self, enc):
        super().__init__()
        self.enc = enc

    def forward(self, hist):
        return self.enc(hist)


class _Head(torch.nn.Module):
    """Interaction + decoder: what follows the encoders in the dense graph."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, ego_enc, grid, mask):
        return self.model.head(ego_enc, grid * mask.unsqueeze(2), mask)


class _OwnHead(torch.nn.Module):
    """Reference head of the scene-level variant: own-frame encodings + offsets -> pred."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, ego_enc, grid, mask, nbr_offset):
        g = (grid + self.model.nbr_offset(nbr_offset)) * mask.unsqueeze(2)
        return self.model.head(ego_enc, g, mask)


PARTS = ("ego_encoder", "nbr_encoder", "head")


def part_path(dense_path: Path, part: str) -> Path:
    """Where the split graph `part` of the dense graph `dense_path` lies: `<stem>.<part>.onnx`."""
    return Path(f"{dense_path.with_suffix('')}.{part}.onnx")


def export_parts(model, dense_path: Path, md: dict[str, str], opset: int = 17, form: str = "fast") -> list[Path]:
    """The same model in three graphs, so that the daemon encodes only occupied neighbour slots:
    `<stem>.ego_encoder.onnx` and `<stem>.nbr_encoder.onnx` ([N,16,2] -> [N,C]) and `<stem>.head.onnx`
    (ego encoding [B,C], grid [B,39,C], mask [B,39] -> pred [B,25,5]). Same weights, same function.

    With `nbr_frame = own` (the scene-level variant) the neighbour encoder takes a history relative to
    its own position at t0 — so the daemon encodes each vehicle once per tick, whatever the number of
    egos it neighbours — and the head takes a fourth input, `nbr_offset` [B,39,2]: each neighbour's
    position at t0 relative to the ego."""
    refuse_noise_input(model)
    model.eval()
    c = model.ego_enc.out_dim
    own = model.nbr_offset is not None
    if form == "fast":
        from .fast import FastEncoder, FastHead

        ego_enc, nbr_enc = FastEncoder(model.ego_enc, model.config), FastEncoder(model.nbr_enc, model.config)
        head = FastHead(model)
    else:
        ego_enc, nbr_enc = _Encoder(model.ego_enc), _Encoder(model.nbr_enc)
        head = _OwnHead(model) if own else _Head(model)
    head_ex = (torch.zeros(2, c), torch.zeros(2, IFACE.n_slots, c), torch.ones(2, IFACE.n_slots))
    head_in = ["ego_enc", "grid", "mask"]
    if own:
        head_ex, head_in = head_ex + (torch.zeros(2, IFACE.n_slots, 2),), head_in + ["nbr_offset"]
    parts = [
        (ego_enc, "ego_encoder", (torch.zeros(3, IFACE.hist_len, 2),), ["hist"], ["enc"]),
        (nbr_enc, "nbr_encoder", (torch.zeros(3, IFACE.hist_len, 2),), ["hist"], ["enc"]),
        (head, "head", head_ex, head_in, [OUTPUT]),
    ]  # fmt: skip
    out = []
    for mod, name, ex, ins, outs in parts:
        mod.eval()  # a new wrapper is in training mode; the exporter would restore that on the shared layers
        path = part_path(dense_path, name)
        torch.onnx.export(mod, ex, str(path), input_names=ins, output_names=outs, opset_version=opset,
                          dynamic_axes={n: {0: "N"} for n in ins + outs}, dynamo=False)  # fmt: skip
        m = onnx.load(str(path))
        del m.metadata_props[:]
        for k, v in {**md, "part": name, "encoding_dim": str(c), "nbr_frame": model.nbr_frame}.items():
            e = m.metadata_props.add()
            e.key, e.value = k, v
        onnx.checker.check_model(m)
        onnx.save(m, str(path))
        out.append(path)
    model.eval()
    return out


def load_parts_ort(dense_path: Path) -> dict:
    """onnxruntime sessions (one thread) for the three split graphs beside `dense_path`."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return {k: ort.InferenceSession(str(part_path(dense_path, k)), so, providers=["CPUExecutionProvider"])
            for k in PARTS}  # fmt: skip


def nbr_rows(ego, nbr, mask, own: bool, src=None):
    """The neighbour encoder's rows as the daemon plans them (src/model.rs, `encoder_rows`): one per
    occupied slot; for a scene-level model (`own`) a history relative to its own t0 position, shared
    through `src` [B, 39] (index of the input whose ego is that neighbour, -1: none) when the source's
    ego history is that history; a source outside the batch (src >= B) is encoded once, from the first
    pair, for every later pair of the same history. Returns (rows, row of each occupied slot, b, s, offsets or None)."""
    b, s = np.nonzero(mask)
    pairs = nbr[b, s]
    if not own:
        return pairs, np.arange(len(b)), b, s, None
    last = pairs[:, -1]
    offset = np.zeros((len(ego), IFACE.n_slots, 2), np.float32)
    offset[b, s] = last
    own_hist = pairs - last[:, None, :]
    rows, row_of, row_of_outside = [], {}, {}
    idx = np.empty(len(b), np.int64)
    for k, (i, j) in enumerate(zip(b, s, strict=True)):
        q = -1 if src is None else int(src[i, j])
        shared = row_of_outside.get(q) if q >= len(ego) else None
        if 0 <= q < len(ego) and np.abs(ego[q] - own_hist[k]).max() < 1e-3:
            if q not in row_of:
                row_of[q] = len(rows)
                rows.append(ego[q])
            idx[k] = row_of[q]
        elif shared is not None and np.abs(rows[shared] - own_hist[k]).max() < 1e-3:
            idx[k] = shared  # a source outside the batch, seen again
        else:
            idx[k] = len(rows)
            if q >= len(ego):
                row_of_outside.setdefault(q, len(rows))
            rows.append(own_hist[k])
    return np.array(rows, np.float32).reshape(-1, IFACE.hist_len, 2), idx, b, s, offset


def run_parts(sess: dict, ego, nbr, mask, src=None) -> np.ndarray:
    """Runs the three parts like the daemon does: encode occupied slots only, scatter, head."""
    e = sess["ego_encoder"].run(None, {"hist": ego})[0]
    own = [i.name for i in sess["head"].get_inputs()][-1] == "nbr_offset"
    hist, idx, b, s, offset = nbr_rows(ego, nbr, mask, own, src)
    grid = np.zeros((len(ego), IFACE.n_slots, e.shape[1]), np.float32)
    if len(b):
        grid[b, s] = sess["nbr_encoder"].run(None, {"hist": np.ascontiguousarray(hist)})[0][idx]
    feed = {"ego_enc": e, "grid": grid, "mask": mask}
    if own:
        feed["nbr_offset"] = offset
    return sess["head"].run(None, feed)[0]


def run_parts_ort(dense_path: Path, ego, nbr, mask) -> np.ndarray:
    return run_parts(load_parts_ort(dense_path), ego, nbr, mask)


def run_ort(path: Path, ego, nbr, mask) -> np.ndarray:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return sess.run([OUTPUT], {"ego_hist": ego, "nbr_hist": nbr, "nbr_mask": mask})[0]


def run_torch(model, ego, nbr, mask) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(ego), torch.from_numpy(nbr), torch.from_numpy(mask)).numpy()


def random_inputs(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(-(IFACE.hist_len - 1), 1) * IFACE.dt_s
    v = rng.uniform(0, 30, (n, 1))
    ego = np.stack([rng.normal(0, 0.2, (n, IFACE.hist_len)), v * t], -1).astype(np.float32)
    ego[:, -1] = 0
    mask = (rng.random((n, IFACE.n_slots)) < 0.3).astype(np.float32)
    nbr = np.zeros((n, IFACE.n_slots, IFACE.hist_len, 2), np.float32)
    for i in range(n):
        for s in np.flatnonzero(mask[i]):
            lane, cell = divmod(s, IFACE.grid_cells)
            x0 = (lane - 1) * 3.66
            y0 = cell * IFACE.cell_m - IFACE.half_range_m
            vn = rng.uniform(0, 30)
            nbr[i, s, :, 0] = x0 + rng.normal(0, 0.2, IFACE.hist_len)
            nbr[i, s, :, 1] = y0 + vn * t
    return ego, nbr, mask


def test_vectors(model, path: Path, real: Samples | None, n_random: int = 4, n_real: int = 4) -> dict:
    """Inputs and expected outputs (torch) for the Rust side; also the ORT-vs-torch difference."""
    ego, nbr, mask = random_inputs(n_random)
    if real is not None and len(real):
        idx = np.argsort(-np.diff(real.ptr))[:n_real]
        e2, n2, m2 = to_dense(real.take(np.sort(idx)))
        ego, nbr, mask = (np.concatenate([a, b]) for a, b in ((ego, e2), (nbr, n2), (mask, m2)))
    want = run_torch(model, ego, nbr, mask)
    got = run_ort(path, ego, nbr, mask)
    # float32 rounding of the model itself: torch in float32 vs float64 on the same inputs
    m64 = copy.deepcopy(model).double()
    with torch.no_grad():
        ref = m64(*(torch.from_numpy(x).double() for x in (ego, nbr, mask))).numpy()
    ort_err = float(np.abs(got - ref).max())
    cases = []
    for i in range(len(ego)):
        slots = np.flatnonzero(mask[i])
        cases.append({
            "kind": "random" if i < n_random else "real",
            "ego_hist": ego[i].round(6).tolist(),
            "nbr": {str(int(s)): nbr[i, s].round(6).tolist() for s in slots},
            "pred": ref[i].astype(np.float32).tolist(),  # the float64 result: the function itself
        })  # fmt: skip
    return {"max_abs_diff_ort_torch": float(np.abs(want - got).max()),
            "max_abs_diff_torch32_torch64": float(np.abs(want - ref).max()),
            "max_abs_diff_ort_torch64": ort_err, "max_abs_output": float(np.abs(ref).max()),
            "cases": cases}  # fmt: skip


def main(argv=None) -> None:
    from .train import load_ckpt

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--ckpt", default="training/runs/final.pt")
    p.add_argument("--out", type=Path, default=Path("models/deeptrack.onnx"))
    p.add_argument("--data", type=Path, default=Path("training/data/cache"))
    p.add_argument("--version", default="deeptrack-sumo-0.1.0")
    p.add_argument("--form", default="fast", choices=["fast", "reference"])
    a = p.parse_args(argv)
    model, ck = load_ckpt(a.ckpt)
    desc_path = a.data / "description.json"
    desc = json.loads(desc_path.read_text()) if desc_path.exists() else {"note": "unknown"}
    extra = {"model_config": json.dumps(ck["model_config"]), "graph_form": a.form, "nbr_frame": model.nbr_frame,
             "kinematic_prior": "cv_last_two_points" if model.kinematic else "none",
             "sigma_calibration": json.dumps([round(float(x), 4) for x in model.sigma_scale]),
             "sigma_floor_m": json.dumps([round(float(x), 4) for x in model.sigma_floor])}  # fmt: skip
    md = metadata(a.version, desc, extra)
    export_onnx(model, a.out, md, form=a.form)
    export_parts(model, a.out, md, form=a.form)
    real = Samples.load(a.data / "test.npz") if (a.data / "test.npz").exists() else None  # SUMO test scenes
    if real is not None:
        real = real.take(np.arange(min(len(real), 5000)))
    tv = test_vectors(model, a.out, real)
    a.out.with_name("test_vectors.json").write_text(json.dumps(tv))
    print(f"[export] {a.out} ({a.out.stat().st_size} bytes), {len(tv['cases'])} cases, max |diff| in m: "
          f"ORT vs torch {tv['max_abs_diff_ort_torch']:.2e}; against torch float64: ORT "
          f"{tv['max_abs_diff_ort_torch64']:.2e}, torch float32 {tv['max_abs_diff_torch32_torch64']:.2e}")  # fmt: skip
    # The export must be as exact as torch's own float32 run: within 2x torch's float32 error of the
    # float64 result, or two float32 ulps of the largest output where that is larger (outputs reach
    # ~150 m, where one ulp is 1.5e-5 m: no float32 graph is exacter than its rounding there)
    ulps = 2 * float(np.spacing(np.float32(tv["max_abs_output"])))
    tol = max(1e-5, ulps, 2 * tv["max_abs_diff_torch32_torch64"])
    if tv["max_abs_diff_ort_torch64"] > tol:
        raise SystemExit(f"ONNX export does not match torch float64 within {tol:.1e}")
    ego, nbr, mask = random_inputs(16, seed=3)
    d = float(np.abs(run_parts_ort(a.out, ego, nbr, mask) - run_ort(a.out, ego, nbr, mask)).max())
    print(f"[export] split graphs vs dense graph max |diff| = {d:.2e}")
    if d > tol:
        raise SystemExit(f"split graphs do not match the dense graph within {tol:.1e}")


if __name__ == "__main__":
    main()
