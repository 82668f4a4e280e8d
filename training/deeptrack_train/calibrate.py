"""Per-horizon calibration of the predicted sigma on held-out data, written into the checkpoint.

The network's sigma comes from an NLL fit on SUMO; on other data its ellipses are too tight or too
wide. `evaluate.calibrate` finds, for each of the 25 future steps, the factor on sigma that puts 95 %
of the truths of a calibration set inside the 95 % ellipse; the model applies it as a fixed buffer
(`TrajectoryModel.sigma_scale`), so the exported graphs carry it. The calibration set is the real
US-101 validation split of `finetune.us101_p1_split` (08:05-08:20, vehicles not fine-tuned on) plus,
with `--sumo-weight`, SUMO validation samples; the test sets (US-101 08:20-08:35, I-80, SUMO test)
never enter it.

    python -m deeptrack_train.calibrate training/runs/ft/best.pt training/runs/final.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .data import NoiseModel, Samples
from .evaluate import SHARED, calibrate, metrics, predict
from .finetune import us101_p1_split
from .train import load_ckpt


def fit(model, sets: list[tuple[Samples, NoiseModel | None]]) -> tuple[np.ndarray, dict]:
    preds, futs = [], []
    for s, noise in sets:
        p, _, f, _ = predict(model, s, noise)
        preds.append(p)
        futs.append(f)
    pred, fut = np.concatenate(preds), np.concatenate(futs)
    before = metrics(pred[..., :2], fut, pred)
    scale = calibrate(pred, fut)
    after_pred = pred.copy()
    after_pred[..., 2:4] *= scale[None, :, None]
    after = metrics(after_pred[..., :2], fut, after_pred)
    return scale, {"n": int(len(pred)), "before_inside_95": before["inside_95"], "after_inside_95": after["inside_95"],
                   "before_nll": before["nll"], "after_nll": after["nll"]}  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--shared", type=Path, default=SHARED)
    p.add_argument("--sumo-val", type=Path, default=Path("training/data/cache/val.npz"))
    p.add_argument("--sumo-samples", type=int, default=0, help="SUMO validation samples added (0 = real only)")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    model, ck = load_ckpt(a.ckpt)
    model.sigma_scale.fill_(1.0)
    sets: list[tuple[Samples, NoiseModel | None]] = [(us101_p1_split(a.shared)["val"], None)]
    if a.sumo_samples:
        va = Samples.load(a.sumo_val)
        idx = np.sort(np.random.default_rng(5).choice(len(va), min(len(va), a.sumo_samples), replace=False))
        sets.append((va.take(idx), NoiseModel()))
    scale, rep = fit(model, sets)
    model.sigma_scale.copy_(torch.from_numpy(scale).float())
    ck["state_dict"] = model.state_dict()
    sets_used = ["us101_p1 val"] + (["sumo val"] if a.sumo_samples else [])
    ck["calibration"] = {**rep, "sigma_scale": scale.tolist(), "sets": sets_used}
    torch.save(ck, a.out)
    print(f"[calibrate] {a.out}: sigma scale per second {scale[4::5].round(2).tolist()}; "
          f"inside 95 % before {np.round(rep['before_inside_95'], 3).tolist()} after "
          f"{np.round(rep['after_inside_95'], 3).tolist()}")  # fmt: skip
    print(json.dumps(ck["calibration"])[:400])


if __name__ == "__main__":
    main()
