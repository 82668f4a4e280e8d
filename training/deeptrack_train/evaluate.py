"""Evaluation: RMSE at 1..5 s, per-second mean RMSE, ADE, FDE, NLL, against CV/CA/CS-LSTM baselines.

    python -m deeptrack_train.evaluate --deeptrack runs/deeptrack/best.pt --cslstm runs/cslstm/best.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .data import NoiseModel, Samples, build_samples, to_batch
from .interface import IFACE
from .model import count_macs, n_params
from .ngsim import read_metric_dir, read_ngsim_raw

HORIZON_IDX = [int(round(s / IFACE.dt_s)) - 1 for s in (1, 2, 3, 4, 5)]  # 4, 9, 14, 19, 24


def _fit_poly(ego: np.ndarray, n_pts: int, deg: int) -> np.ndarray:
    """Least-squares polynomial in time through the last n_pts history points, extrapolated."""
    dt = IFACE.dt_s
    th = np.arange(-(n_pts - 1), 1) * dt
    tf = np.arange(1, IFACE.fut_len + 1) * dt
    V = np.vander(th, deg + 1)
    coef = np.linalg.lstsq(V, ego[:, -n_pts:, :].transpose(1, 0, 2).reshape(n_pts, -1), rcond=None)[0]
    out = np.vander(tf, deg + 1) @ coef
    return out.reshape(IFACE.fut_len, len(ego), 2).transpose(1, 0, 2)


def constant_velocity(ego: np.ndarray, n_pts: int = 6) -> np.ndarray:
    """CV: straight line through the last second of history (least squares), extrapolated 5 s."""
    return _fit_poly(ego, n_pts, 1)


def constant_acceleration(ego: np.ndarray, n_pts: int = 11) -> np.ndarray:
    """CA: quadratic through the last 2 s of history (least squares), extrapolated 5 s."""
    return _fit_poly(ego, n_pts, 2)


def metrics(mu: np.ndarray, fut: np.ndarray, nll_pts: np.ndarray | None = None) -> dict:
    err2 = ((mu - fut) ** 2).sum(-1)  # [N, 25]
    d = np.sqrt(err2)
    rmse = [float(np.sqrt(err2[:, i].mean())) for i in HORIZON_IDX]
    per_sec = [float(np.sqrt(err2[:, 5 * k:5 * (k + 1)].mean())) for k in range(5)]
    out = {"rmse_m": rmse, "rmse_per_second_mean_m": per_sec, "ade_m": float(d.mean()),
           "fde_m": float(d[:, -1].mean()), "nll": None}  # fmt: skip
    if nll_pts is not None:
        out["nll"] = float(nll_pts.mean())
        out["nll_at_s"] = [float(nll_pts[:, i].mean()) for i in HORIZON_IDX]
    return out


def gaussian_nll(pred: np.ndarray, fut: np.ndarray) -> np.ndarray:
    """Per-point bivariate Gaussian NLL [N, 25] (nats), metres."""
    mux, muy, sx, sy, rho = (pred[..., k] for k in range(5))
    dx, dy = fut[..., 0] - mux, fut[..., 1] - muy
    omr = 1 - rho**2
    z = (dx / sx) ** 2 + (dy / sy) ** 2 - 2 * rho * dx * dy / (sx * sy)
    return z / (2 * omr) + np.log(sx * sy) + 0.5 * np.log(omr) + np.log(2 * np.pi)


def predict(model, s: Samples, noise: NoiseModel | None, seed: int = 4321, batch: int = 1024):
    """Model predictions [N,25,5] and the (noisy) ego histories and futures used."""
    rng = np.random.default_rng(seed)
    preds, egos, futs = [], [], []
    model.eval()
    with torch.no_grad():
        for i in range(0, len(s), batch):
            b = to_batch(s.take(np.arange(i, min(i + batch, len(s)))), noise, rng)
            preds.append(model.forward_sparse(b["ego"], b["nbr"], b["nbr_index"]).numpy())
            egos.append(b["ego"].numpy())
            futs.append(b["fut"].numpy())
    return np.concatenate(preds), np.concatenate(egos), np.concatenate(futs)


def evaluate_dataset(s: Samples, models: dict, noise: NoiseModel | None) -> dict:
    res: dict = {"n_samples": int(len(s)), "mean_neighbours": float(np.diff(s.ptr).mean()), "models": {}}
    ego = fut = None
    for name, m in models.items():
        pred, ego, fut = predict(m, s, noise)
        res["models"][name] = metrics(pred[..., :2], fut, gaussian_nll(pred, fut))
    if ego is None:  # no learned model: draw the same noisy inputs the models would have seen
        b = to_batch(s, noise, np.random.default_rng(4321))
        ego, fut = b["ego"].numpy(), b["fut"].numpy()
    res["models"]["cv"] = metrics(constant_velocity(ego), fut)
    res["models"]["ca"] = metrics(constant_acceleration(ego), fut)
    return res


def markdown_table(m: dict) -> str:
    paper = {"rmse_m": [0.47, 1.08, 1.83, 2.75, 3.89]}
    lines = ["| dataset | model | n | RMSE 1 s | 2 s | 3 s | 4 s | 5 s | ADE | FDE | NLL |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for ds, d in m["datasets"].items():
        for name, r in d["models"].items():
            nll = f"{r['nll']:.2f}" if r.get("nll") is not None else "–"
            lines.append(f"| {ds} | {name} | {d['n_samples']} | " + " | ".join(f"{x:.2f}" for x in r["rmse_m"])
                         + f" | {r['ade_m']:.2f} | {r['fde_m']:.2f} | {nll} |")  # fmt: skip
    lines.append("| NGSIM (paper) | DeepTrack | – | " + " | ".join(f"{x:.2f}" for x in paper["rmse_m"])
                 + " | – | – | – |")  # fmt: skip
    return "\n".join(lines) + "\n"


def plot(m: dict, out: Path, examples: dict | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dsets = list(m["datasets"])
    fig, axes = plt.subplots(1, len(dsets), figsize=(5 * len(dsets), 4), squeeze=False)
    for ax, ds in zip(axes[0], dsets, strict=True):
        for name, r in m["datasets"][ds]["models"].items():
            ax.plot([1, 2, 3, 4, 5], r["rmse_m"], marker="o", label=name)
        if ds.startswith("sumo"):
            ax.plot([1, 2, 3, 4, 5], [0.47, 1.08, 1.83, 2.75, 3.89], "k--", label="paper (NGSIM)")
        ax.set_title(f"{ds} (n={m['datasets'][ds]['n_samples']})")
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel("RMSE (m)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "rmse_vs_horizon.png", dpi=110)
    plt.close(fig)
    if examples:
        s, pred, ego, fut = examples["samples"], examples["pred"], examples["ego"], examples["fut"]
        idx = examples["idx"]
        fig, axes = plt.subplots(1, len(idx), figsize=(4 * len(idx), 6), squeeze=False)
        for ax, i in zip(axes[0], idx, strict=True):
            for r in range(s.ptr[i], s.ptr[i + 1]):
                ax.plot(s.nbr[r, :, 0], s.nbr[r, :, 1], color="0.6", lw=1)
                ax.plot(s.nbr[r, -1, 0], s.nbr[r, -1, 1], "s", color="0.6", ms=4)
            ax.plot(ego[i, :, 0], ego[i, :, 1], "b.-", label="history")
            ax.plot(fut[i, :, 0], fut[i, :, 1], "g.-", label="truth")
            ax.plot(pred[i, :, 0], pred[i, :, 1], "r.-", label="prediction")
            for k in range(4, 25, 5):
                ax.add_patch(matplotlib.patches.Ellipse(
                    (pred[i, k, 0], pred[i, k, 1]), 2 * pred[i, k, 2], 2 * pred[i, k, 3],
                    fill=False, color="r", alpha=0.5))  # fmt: skip
            ax.set_xlim(-7, 7)
            ax.set_xlabel("x lateral (m)")
            ax.set_ylabel("y longitudinal (m)")
            ax.set_title(f"vehicle {s.vid[i]} t0={s.t0[i]:.1f}s")
        axes[0][0].legend(loc="upper left")
        fig.tight_layout()
        fig.savefig(out / "examples.png", dpi=100)
        plt.close(fig)


def main(argv=None) -> None:
    from .train import load_ckpt

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--deeptrack", default="training/runs/deeptrack/best.pt")
    p.add_argument("--cslstm", default="training/runs/cslstm/best.pt")
    p.add_argument("--data", default="training/data/cache")
    p.add_argument("--us101", default="../shared/data/ngsim-real/us101-0805-0835")
    p.add_argument("--i80", default="../shared/data/ngsim-real/i80-1600-first-minute/"
                   "smoothed_trajectories-0400-0415_deli_downsampled_by_4_0-1mins_no_overlap.csv")
    p.add_argument("--out", default="models")
    p.add_argument("--max-test", type=int, default=0)
    p.add_argument("--noise-x", type=float, default=0.15)
    p.add_argument("--noise-y", type=float, default=0.30)
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    models = {}
    dt, ck = load_ckpt(a.deeptrack)
    models["deeptrack"] = dt
    if a.cslstm and Path(a.cslstm).exists():
        models["cslstm"], _ = load_ckpt(a.cslstm)
    test = Samples.load(Path(a.data) / "test.npz")
    if a.max_test and len(test) > a.max_test:
        test = test.take(np.sort(np.random.default_rng(0).choice(len(test), a.max_test, replace=False)))
    noise = NoiseModel(a.noise_x, a.noise_y)
    res = {"datasets": {}, "noise_model": {"sigma_x_m": a.noise_x, "sigma_y_m": a.noise_y}}
    res["datasets"]["sumo_test"] = evaluate_dataset(test, models, noise)
    # real data: no synthetic noise (it carries its own measurement noise)
    if Path(a.us101).exists():
        us = build_samples(read_metric_dir(a.us101), anchor_stride=1)
        res["datasets"]["us101_real"] = evaluate_dataset(us, models, None)
    if Path(a.i80).exists():
        i80 = build_samples(read_ngsim_raw(a.i80), anchor_stride=1)
        if len(i80):
            res["datasets"]["i80_real_2hz"] = evaluate_dataset(i80, models, None)
    res["deeptrack"] = {"params": n_params(dt), "macs": count_macs(dt), "paper_params": 109099,
                        "paper_macs": 2804419}  # fmt: skip
    if "cslstm" in models:
        res["cslstm"] = {"params": n_params(models["cslstm"]), "macs": count_macs(models["cslstm"])}
    onnx = out / "deeptrack.onnx"
    if onnx.exists():
        res["deeptrack"]["onnx_bytes"] = onnx.stat().st_size
    (out / "metrics.json").write_text(json.dumps(res, indent=1))
    (out / "metrics.md").write_text(markdown_table(res))
    pred, ego, fut = predict(dt, test.take(np.arange(min(len(test), 2000))), noise)
    sub = test.take(np.arange(min(len(test), 2000)))
    busy = np.argsort(-np.diff(sub.ptr))[:40]
    idx = [int(busy[k]) for k in (0, 10, 20, 30) if k < len(busy)]
    plot(res, out, {"samples": sub, "pred": pred, "ego": ego, "fut": fut, "idx": idx})
    print(markdown_table(res))


if __name__ == "__main__":
    main()
