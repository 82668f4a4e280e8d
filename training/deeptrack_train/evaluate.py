"""Evaluation on what the model never saw, beside physics baselines on the same samples.

Datasets (`datasets`): the SUMO validation scenarios (training families, new seeds), the SUMO test
scenarios (a layout family and car-following models never used in training), and the real NGSIM
fragments of ../shared: US-101 08:05-08:20 (`us101_p1`: the calibration set, see `calibrate`),
US-101 08:20-08:35 (`us101_p2`) and the 2 Hz I-80 minute — the last two never touch training or
calibration. SUMO histories get the tracker noise model (data.NoiseModel, fixed seed); real data is
used as recorded.

Figures per model and dataset: RMSE at 1..5 s (CS-LSTM convention), ADE, FDE, NLL, the share of truths
inside the 1-sigma and 95 % ellipses of the predicted Gaussian per horizon, and RMSE by regime (speed
band, lane change or not, neighbours or not). Baselines: `baselines.py` (CV from the last two points,
CV least squares over 1 s, CA, IDM).

    python -m deeptrack_train.evaluate --deeptrack training/runs/dt/best.pt --out models
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from .baselines import constant_acceleration, constant_velocity, constant_velocity_2pt, idm, leader_histories
from .data import NoiseModel, Samples, build_samples, to_batch
from .interface import IFACE
from .model import count_macs, n_params, noise_channels
from .ngsim import read_metric_dir, read_ngsim_raw

HORIZON_IDX = [int(round(s / IFACE.dt_s)) - 1 for s in (1, 2, 3, 4, 5)]  # 4, 9, 14, 19, 24
CHI2_1SIGMA = 1.0  # Mahalanobis^2 inside the 1-sigma ellipse (2-d: 39.3 % of a true Gaussian)
CHI2_95 = 5.991464547107979  # chi-square(2) 95 % quantile
SHARED = Path("../shared/data/ngsim-real")
US101_0820_MS = 1118848785200  # Global_Time of 08:20:00 (../shared README: 08:05 = 1118847885200)
SPEED_BANDS = [(0.0, 5.0), (5.0, 15.0), (15.0, 25.0), (25.0, 60.0)]
BASELINES = ("cv", "cv_ls", "ca", "idm")


def mahalanobis2(pred: np.ndarray, fut: np.ndarray) -> np.ndarray:
    """[N, 25] squared Mahalanobis distance of the truth under each predicted Gaussian."""
    mux, muy, sx, sy, rho = (pred[..., k].astype(np.float64) for k in range(5))
    dx, dy = (fut[..., 0] - mux) / sx, (fut[..., 1] - muy) / sy
    return (dx * dx + dy * dy - 2 * rho * dx * dy) / (1 - rho * rho)


def gaussian_nll(pred: np.ndarray, fut: np.ndarray) -> np.ndarray:
    """Per-point bivariate Gaussian NLL [N, 25] (nats), metres."""
    sx, sy, rho = (pred[..., k].astype(np.float64) for k in (2, 3, 4))
    return 0.5 * mahalanobis2(pred, fut) + np.log(sx * sy) + 0.5 * np.log(1 - rho * rho) + np.log(2 * np.pi)


def metrics(mu: np.ndarray, fut: np.ndarray, pred: np.ndarray | None = None) -> dict:
    err2 = ((mu - fut) ** 2).sum(-1)  # [N, 25]
    d = np.sqrt(err2)
    out = {"rmse_m": [float(np.sqrt(err2[:, i].mean())) for i in HORIZON_IDX],
           "rmse_per_second_mean_m": [float(np.sqrt(err2[:, 5 * k:5 * (k + 1)].mean())) for k in range(5)],
           "ade_m": float(d.mean()), "fde_m": float(d[:, -1].mean()), "nll": None}  # fmt: skip
    if pred is not None:
        m2 = mahalanobis2(pred, fut)
        nll = gaussian_nll(pred, fut)
        out["nll"] = float(nll.mean())
        out["nll_at_s"] = [float(nll[:, i].mean()) for i in HORIZON_IDX]
        out["inside_1sigma"] = [float((m2[:, i] <= CHI2_1SIGMA).mean()) for i in HORIZON_IDX]
        out["inside_95"] = [float((m2[:, i] <= CHI2_95).mean()) for i in HORIZON_IDX]
    return out


def predict(model, s: Samples, noise: NoiseModel | None, seed: int = 4321, batch: int = 1024):
    """Model predictions [N,25,5] and the (noisy) inputs used: ego [N,16,2], fut [N,25,2] and the
    neighbours the tracker reported (nbr [M,16,2], index [M] = sample * 39 + slot)."""
    ego, fut, nbr, index, batches = noisy_inputs(s, noise, seed, batch)
    return run_batches(model, batches), ego, fut, (nbr, index)


def run_batches(model, batches: list[dict]) -> np.ndarray:
    """[N,25,5] predictions on the batches of `noisy_inputs`."""
    model.eval()
    with torch.no_grad():
        preds = [model.forward_sparse(b["ego"], b["nbr"], b["nbr_index"]).numpy() for b in batches]
    return np.concatenate(preds) if preds else np.zeros((0, IFACE.fut_len, 5), np.float32)


def noisy_inputs(s: Samples, noise: NoiseModel | None, seed: int = 4321, batch: int = 1024):
    """The (ego, fut, nbr, index) draw that `predict` feeds a model (fixed seed, fixed batches), and
    the batches themselves."""
    rng = np.random.default_rng(seed)
    batches = [to_batch(s.take(np.arange(i, min(i + batch, len(s)))), noise, rng) for i in range(0, len(s), batch)]
    if not batches:
        z = np.zeros
        return z((0, IFACE.hist_len, 2)), z((0, IFACE.fut_len, 2)), z((0, IFACE.hist_len, 2)), z(0, np.int64), []
    ego = np.concatenate([b["ego"].numpy() for b in batches])
    fut = np.concatenate([b["fut"].numpy() for b in batches])
    nbr = np.concatenate([b["nbr"].numpy() for b in batches])
    index = np.concatenate([b["nbr_index"].numpy() + i * batch * IFACE.n_slots for i, b in enumerate(batches)])
    return ego, fut, nbr, index, batches


def baseline_predictions(ego: np.ndarray, nbr: np.ndarray, index: np.ndarray) -> dict[str, np.ndarray]:
    lead = leader_histories(len(ego), index // IFACE.n_slots, index % IFACE.n_slots, nbr)
    return {"cv": constant_velocity_2pt(ego), "cv_ls": constant_velocity(ego), "ca": constant_acceleration(ego),
            "idm": idm(ego, lead)}  # fmt: skip


def regimes(s: Samples, ego: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks: speed band of the ego at t0 (true history), lane change within the 5 s or not,
    neighbours in the grid or not."""
    v = np.abs(s.ego[:, -1, 1] - s.ego[:, -2, 1]) / IFACE.dt_s
    lat = np.abs(s.fut[:, -1, 0])
    nb = np.diff(s.ptr)
    out = {f"speed {lo:g}-{hi:g} m/s": (v >= lo) & (v < hi) for lo, hi in SPEED_BANDS}
    out["lane change (|dx| at 5 s > 2 m)"] = lat > 2.0
    out["lane keeping"] = lat <= 2.0
    out["neighbours"] = nb > 0
    out["no neighbours"] = nb == 0
    return out


def noise_level_percentiles(ego: np.ndarray) -> dict[str, list[float]]:
    """The 10th, 50th and 90th percentiles of the histories' noise level (`model.noise_channels`), per
    axis: how clean the inputs of a set look to the network."""
    if not len(ego):
        return {}
    c = noise_channels(torch.as_tensor(ego, dtype=torch.float64)).numpy()
    return {a: np.percentile(c[:, i], [10, 50, 90]).round(3).tolist() for i, a in enumerate(("across", "along"))}


def evaluate_dataset(s: Samples, models: dict, noise: NoiseModel | None, regime_table: bool = True) -> dict:
    res: dict = {"n_samples": int(len(s)), "mean_neighbours": float(np.diff(s.ptr).mean()) if len(s) else 0.0,
                 "models": {}}  # fmt: skip
    preds = {}
    ego, fut, nbr, index, batches = noisy_inputs(s, noise)  # one noise draw for every model
    res["noise_level_p10_p50_p90"] = noise_level_percentiles(ego)
    for name, m in models.items():
        pred = run_batches(m, batches)
        preds[name] = pred
        res["models"][name] = metrics(pred[..., :2], fut, pred)
    base = baseline_predictions(ego, nbr, index)
    for name, mu in base.items():
        res["models"][name] = metrics(mu, fut)
    if regime_table:
        mus = {**{k: p[..., :2] for k, p in preds.items()}, **base}
        res["regimes"] = {}
        for rname, mask in regimes(s, ego).items():
            if mask.sum() < 50:
                continue
            rm = {k: metrics(mu[mask], fut[mask])["rmse_m"] for k, mu in mus.items()}
            res["regimes"][rname] = {"n": int(mask.sum()), **rm}
    return res


def us101_p1_vehicles(sc) -> set[int]:
    """Ids of the US-101 vehicles first seen before 08:20 (the first recording period)."""
    cut = (US101_0820_MS - sc.t0_ms) / 1000.0
    return {v for v, sl in sc.tracks().items() if sc.t[sl].min() < cut}


def us101_periods(shared: Path = SHARED) -> dict[str, Samples]:
    """US-101 fragments split by recording period: vehicles that enter before 08:20 (p1) and after."""
    sc = read_metric_dir(shared / "us101-0805-0835")
    p1 = us101_p1_vehicles(sc)
    return {"us101_p1": build_samples(sc, anchor_stride=1, vids=p1),
            "us101_p2": build_samples(sc, anchor_stride=1, vids=set(np.unique(sc.vid).tolist()) - p1)}  # fmt: skip


def i80_minute(shared: Path = SHARED) -> Samples:
    return build_samples(read_ngsim_raw(next((shared / "i80-1600-first-minute").glob("*.csv"))), anchor_stride=1)


def datasets(cache: Path, shared: Path | None = SHARED,
             max_sumo: int = 0) -> dict[str, tuple[Samples, NoiseModel | None]]:  # fmt: skip
    out = {}
    for split, name in (("val", "sumo_val_seen_layouts"), ("test", "sumo_test_unseen_layout")):
        s = Samples.load(cache / f"{split}.npz")
        if max_sumo and len(s) > max_sumo:
            s = s.take(np.sort(np.random.default_rng(0).choice(len(s), max_sumo, replace=False)))
        out[name] = (s, NoiseModel())
    # the unseen layout as simulated: what a clean (lidar-grade) tracker would give the model
    out["sumo_test_unseen_layout_clean"] = (out["sumo_test_unseen_layout"][0], None)
    if shared is not None and shared.exists():
        for k, s in us101_periods(shared).items():
            out[k] = (s, None)
        out["i80_2hz"] = (i80_minute(shared), None)
    return out


def markdown_table(m: dict) -> str:
    lines = ["| dataset | model | n | RMSE 1 s | 2 s | 3 s | 4 s | 5 s | vs CV at 5 s | NLL | in 95 % ellipse 1–5 s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for ds, d in m["datasets"].items():
        cv5 = d["models"]["cv"]["rmse_m"][4]
        for name, r in d["models"].items():
            nll = f"{r['nll']:.2f}" if r.get("nll") is not None else "–"
            cov = " / ".join(f"{x:.2f}" for x in r["inside_95"]) if "inside_95" in r else "–"
            lines.append(f"| {ds} | {name} | {d['n_samples']} | " + " | ".join(f"{x:.2f}" for x in r["rmse_m"])
                         + f" | {100 * (r['rmse_m'][4] / cv5 - 1):+.0f} % | {nll} | {cov} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def regime_table(m: dict, model: str = "deeptrack") -> str:
    lines = ["| dataset | regime | n | model RMSE 1 / 3 / 5 s | CV | IDM |", "|---|---|---|---|---|---|"]
    for ds, d in m["datasets"].items():
        for rname, r in d.get("regimes", {}).items():
            if model not in r:
                continue
            f = lambda v: " / ".join(f"{v[i]:.2f}" for i in (0, 2, 4))  # noqa: E731
            lines.append(f"| {ds} | {rname} | {r['n']} | {f(r[model])} | {f(r['cv'])} | {f(r['idm'])} |")
    return "\n".join(lines) + "\n"


def plot(m: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dsets = list(m["datasets"])
    fig, axes = plt.subplots(2, len(dsets), figsize=(4.2 * len(dsets), 7), squeeze=False)
    for ax, cax, ds in zip(axes[0], axes[1], dsets, strict=True):
        for name, r in m["datasets"][ds]["models"].items():
            ax.plot([1, 2, 3, 4, 5], r["rmse_m"], marker="o", label=name)
            if "inside_95" in r:
                cax.plot([1, 2, 3, 4, 5], r["inside_95"], marker="o", label=f"{name} 95 %")
                cax.plot([1, 2, 3, 4, 5], r["inside_1sigma"], marker="s", ls="--", label=f"{name} 1σ")
        cax.axhspan(0.90, 0.98, color="g", alpha=0.1)
        cax.axhline(0.393, color="k", lw=0.5)
        ax.set_title(f"{ds} (n={m['datasets'][ds]['n_samples']})", fontsize=9)
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel("RMSE (m)")
        cax.set_ylabel("share of truths inside")
        cax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        cax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "rmse_vs_horizon.png", dpi=100)
    plt.close(fig)


def main(argv=None) -> None:
    from .train import load_ckpt

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--deeptrack", default="training/runs/dt/best.pt")
    p.add_argument("--extra", nargs="*", default=[], help="name=checkpoint, evaluated beside it")
    p.add_argument("--data", type=Path, default=Path("training/data/cache"))
    p.add_argument("--shared", type=Path, default=SHARED)
    p.add_argument("--out", type=Path, default=Path("models"))
    p.add_argument("--max-sumo", type=int, default=0, help="subsample the SUMO sets (0 = all)")
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    dt, ck = load_ckpt(a.deeptrack)
    models = {"deeptrack": dt}
    for e in a.extra:
        name, path = e.split("=", 1)
        models[name] = load_ckpt(path)[0]
    res = {"datasets": {}, "noise_model": NoiseModel().__dict__, "checkpoint": a.deeptrack,
           "sigma_scale": dt.sigma_scale.tolist(), "sigma_floor_m": dt.sigma_floor.tolist()}  # fmt: skip
    for name, (s, noise) in datasets(a.data, a.shared, a.max_sumo).items():
        res["datasets"][name] = evaluate_dataset(s, models, noise)
        print(f"[evaluate] {name}: " + ", ".join(f"{k} {v['rmse_m'][4]:.2f}" for k, v in
                                                 res["datasets"][name]["models"].items()), flush=True)  # fmt: skip
        levels = res["datasets"][name]["noise_level_p10_p50_p90"]
        print(f"[evaluate] {name}: noise level p10/p50/p90 {levels}", flush=True)
    res["deeptrack"] = {"params": n_params(dt), "macs": count_macs(dt), "paper_params": 109099,
                        "paper_macs": 2804419}  # fmt: skip
    onnx = a.out / "deeptrack.onnx"
    if onnx.exists():
        res["deeptrack"]["onnx_bytes"] = onnx.stat().st_size
    (a.out / "metrics.json").write_text(json.dumps(res, indent=1))
    (a.out / "metrics.md").write_text(markdown_table(res) + "\n" + regime_table(res))
    plot(res, a.out)
    print(markdown_table(res))
    print(regime_table(res))


if __name__ == "__main__":
    main()
