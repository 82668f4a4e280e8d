"""Offline evaluation of the shipped ONNX model on one recording window, exactly the vehicles and anchors
that `deeptrack replay` scores (every vehicle, every 0.2 s anchor with 3 s of history and 5 s of future,
no synthetic noise). Replay figures must agree with these within 2 %.

    python -m deeptrack_train.offline_scene training/data/sumo_holdout/sumo_run101.csv --from-s 600 --duration-s 300
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .baselines import constant_velocity_2pt
from .data import build_samples, to_dense
from .evaluate import metrics
from .ngsim import read_any


def evaluate_window(path: Path, onnx: Path, from_s: float, duration_s: float | None, batch: int = 256) -> dict:
    sc = read_any(path)
    to = np.inf if duration_s is None else from_s + duration_s
    sc = sc.subset((sc.t >= from_s) & (sc.t < to))
    s = build_samples(sc, anchor_stride=1)
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(onnx), so, providers=["CPUExecutionProvider"])
    preds = []
    for i in range(0, len(s), batch):
        e, n, m = to_dense(s.take(np.arange(i, min(i + batch, len(s)))))
        preds.append(sess.run(None, {"ego_hist": e, "nbr_hist": n, "nbr_mask": m})[0])
    p = np.concatenate(preds).astype(np.float64)
    fut = s.fut.astype(np.float64)
    out = {"file": str(path), "from_s": from_s, "duration_s": duration_s, "n_samples": int(len(s)),
           "deeptrack": metrics(p[..., :2], fut, p),
           "cv": metrics(constant_velocity_2pt(s.ego.astype(np.float64)), fut)}  # fmt: skip
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("path", type=Path)
    p.add_argument("--onnx", type=Path, default=Path("models/deeptrack.onnx"))
    p.add_argument("--from-s", type=float, default=0.0)
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    r = evaluate_window(a.path, a.onnx, a.from_s, a.duration_s)
    text = json.dumps(r, indent=1)
    if a.json:
        a.json.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
