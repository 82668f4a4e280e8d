"""Per-horizon calibration of the predicted sigma on held-out data, written into the checkpoint.

The network's sigma comes from an NLL fit on SUMO and real US-101 fragments; on other data its ellipses
are too tight or too wide. The calibrated sigma at future step t is

    sigma' = sqrt((a_t * sigma)^2 + (k * t_s)^2)

- a_t, one factor per step: the smallest that puts 95 % of the truths inside the 95 % ellipse in every
  stratum of the calibration set (samples with neighbours in the grid, and without). The strata are
  there because the network learned neighbour density as a cue for "SUMO" (dense SUMO grids, sparse
  real fragments): with neighbours it predicts about half the sigma for the same real error, so a
  factor fitted on the mostly empty real grids leaves dense real scenes (whole-scene NGSIM, I-80)
  overconfident.
- k (m/s), one floor that grows with the horizon like an unmodelled velocity error: the real error the
  network does not see in its inputs. Chosen on a grid by the calibration set's mean NLL (with a_t
  refitted for each k), so no test set enters the choice.

The model applies both as fixed buffers (`TrajectoryModel.sigma_scale`, `sigma_floor`), so the exported
graphs carry them. The calibration set is the real US-101 validation split of `finetune.us101_p1_split`
(08:05-08:20, vehicles not fine-tuned on) plus, with `--sumo-samples`, SUMO validation samples (their
own strata); the test sets (US-101 08:20-08:35, I-80, SUMO test) never enter it.

    python -m deeptrack_train.calibrate training/runs/ft_head2/best.pt training/runs/final.pt
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .data import NoiseModel, Samples
from .evaluate import CHI2_95, SHARED, gaussian_nll, mahalanobis2, metrics, predict
from .finetune import us101_p1_split
from .model import horizon_times
from .train import load_ckpt

STEP_S = horizon_times(torch.float64).numpy()  # [25] horizon of each future step (s)
FLOOR_GRID = tuple(np.round(np.arange(0.0, 0.42, 0.02), 2))  # candidate k (m/s)


@dataclass
class Fit:
    scale: np.ndarray  # [25] a_t
    floor_m: np.ndarray  # [25] k * t_s
    floor_k: float  # m/s
    nll: float  # mean NLL of the calibration set with this fit


def apply(pred: np.ndarray, scale: np.ndarray, floor_m: np.ndarray) -> np.ndarray:
    """[N,T,5] predictions with sigma' = sqrt((scale * sigma)^2 + floor^2) (scale, floor [T])."""
    out = pred.astype(np.float64, copy=True)
    s = out[..., 2:4] * scale[None, :, None]
    out[..., 2:4] = np.sqrt(s * s + (floor_m**2)[None, :, None])
    return out


def min_scale(pred: np.ndarray, fut: np.ndarray, floor_m: np.ndarray, target: float = 0.95,
              iters: int = 40) -> np.ndarray:  # fmt: skip
    """[T] smallest factor per step with `target` of the truths inside the 95 % ellipse (the share
    inside grows with the factor, so bisection on [1e-3, 20])."""
    lo, hi = np.full(pred.shape[1], 1e-3), np.full(pred.shape[1], 20.0)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        inside = (mahalanobis2(apply(pred, mid, floor_m), fut) <= CHI2_95).mean(0)
        ok = inside >= target
        hi, lo = np.where(ok, mid, hi), np.where(ok, lo, mid)
    return hi


def fit_calibration(strata: list[tuple[np.ndarray, np.ndarray]], ks=FLOOR_GRID, target: float = 0.95) -> Fit:
    """The a_t / k fit above on strata of (pred [N,T,5] with uncalibrated sigma, fut [N,T,2])."""
    pred = np.concatenate([p for p, _ in strata])
    fut = np.concatenate([f for _, f in strata])
    best: Fit | None = None
    for k in ks:
        floor_m = float(k) * STEP_S
        scale = np.max([min_scale(p, f, floor_m, target) for p, f in strata], axis=0)
        nll = float(gaussian_nll(apply(pred, scale, floor_m), fut).mean())
        if best is None or nll < best.nll:
            best = Fit(scale, floor_m, float(k), nll)
    assert best is not None
    return best


def neighbour_strata(s: Samples, pred: np.ndarray, fut: np.ndarray, min_n: int = 300) -> list:
    """(pred, fut) of the samples with neighbours and of those without (a stratum under `min_n`
    samples joins the other)."""
    has = np.diff(s.ptr) > 0
    parts = [m for m in (has, ~has) if m.sum() >= min_n]
    if len(parts) < 2:
        return [(pred, fut)]
    return [(pred[m], fut[m]) for m in parts]


def fit(model, sets: list[tuple[Samples, NoiseModel | None]]) -> tuple[Fit, dict]:
    strata, preds, futs = [], [], []
    for s, noise in sets:
        p, _, f, _ = predict(model, s, noise)
        strata += neighbour_strata(s, p, f)
        preds.append(p)
        futs.append(f)
    pred, fut = np.concatenate(preds), np.concatenate(futs)
    before = metrics(pred[..., :2], fut, pred)
    cal = fit_calibration(strata)
    after_pred = apply(pred, cal.scale, cal.floor_m)
    after = metrics(after_pred[..., :2], fut, after_pred)
    per_stratum = [metrics(p[..., :2], f, apply(p, cal.scale, cal.floor_m))["inside_95"] for p, f in strata]
    return cal, {"n": int(len(pred)), "strata_n": [len(p) for p, _ in strata],
                 "before_inside_95": before["inside_95"], "after_inside_95": after["inside_95"],
                 "after_inside_95_per_stratum": per_stratum, "before_nll": before["nll"],
                 "after_nll": after["nll"]}  # fmt: skip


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
    model.sigma_floor.fill_(0.0)
    sets: list[tuple[Samples, NoiseModel | None]] = [(us101_p1_split(a.shared)["val"], None)]
    if a.sumo_samples:
        va = Samples.load(a.sumo_val)
        idx = np.sort(np.random.default_rng(5).choice(len(va), min(len(va), a.sumo_samples), replace=False))
        sets.append((va.take(idx), NoiseModel()))
    cal, rep = fit(model, sets)
    model.sigma_scale.copy_(torch.from_numpy(cal.scale).float())
    model.sigma_floor.copy_(torch.from_numpy(cal.floor_m).float())
    ck["state_dict"] = model.state_dict()
    sets_used = ["us101_p1 val"] + (["sumo val"] if a.sumo_samples else [])
    ck["calibration"] = {**rep, "sigma_scale": cal.scale.tolist(), "sigma_floor_m": cal.floor_m.tolist(),
                         "floor_k_m_per_s": cal.floor_k, "sets": sets_used,
                         "strata": "neighbours present / absent, per set"}  # fmt: skip
    torch.save(ck, a.out)
    print(f"[calibrate] {a.out}: sigma factor per second {cal.scale[4::5].round(2).tolist()}, floor "
          f"{cal.floor_k:.2f} m/s x horizon; inside 95 % before {np.round(rep['before_inside_95'], 3).tolist()} "
          f"after {np.round(rep['after_inside_95'], 3).tolist()}, per stratum "
          f"{[np.round(x, 3).tolist() for x in rep['after_inside_95_per_stratum']]}")  # fmt: skip
    print(json.dumps(ck["calibration"])[:600])


if __name__ == "__main__":
    main()
