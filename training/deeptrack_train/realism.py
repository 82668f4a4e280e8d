"""Do the SUMO scenes (with the tracker noise model) look like the real fragments?

Side by side for SUMO training scenes (clean and with `data.NoiseModel`), real US-101 and the I-80
minute: speed, longitudinal acceleration and jerk at 5 Hz (from the model's own 3 s histories), the
acceleration spectrum, time headways (NGSIM's Time_Headway column) and lane changes per vehicle-km.
Writes <out>/realism.png and <out>/realism.json.

    python -m deeptrack_train.realism --scenes training/data/sumo/train --out models
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .data import NoiseModel, Samples, build_samples
from .evaluate import SHARED, i80_minute
from .interface import IFACE
from .ngsim import lane_from_x, read_metric_dir, read_ngsim_raw

DT = IFACE.dt_s


def kinematics(hist: np.ndarray) -> dict[str, np.ndarray]:
    """Speed, longitudinal acceleration, jerk and lateral acceleration from [N, 16, 2] histories."""
    v = np.diff(hist[..., 1], axis=1) / DT
    a = np.diff(v, axis=1) / DT
    ax = np.diff(hist[..., 0], n=2, axis=1) / DT**2
    return {"speed": v[:, -1], "acc": a.ravel(), "jerk": (np.diff(a, axis=1) / DT).ravel(), "acc_lat": ax.ravel()}


def acc_spectrum(hist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean power spectrum of the longitudinal acceleration over the 14-point windows."""
    a = np.diff(hist[..., 1], n=2, axis=1) / DT**2
    a = a - a.mean(1, keepdims=True)
    p = (np.abs(np.fft.rfft(a * np.hanning(a.shape[1]), axis=1)) ** 2).mean(0)
    return np.fft.rfftfreq(a.shape[1], DT), p


def headways(csv_cols: np.ndarray) -> np.ndarray:
    h = csv_cols[(csv_cols > 0) & (csv_cols < 10)]
    return h


def lane_changes_per_km(vid: np.ndarray, lane: np.ndarray, y: np.ndarray) -> float:
    order = np.lexsort((y, vid))
    vid, lane, y = vid[order], lane[order], y[order]
    same = vid[1:] == vid[:-1]
    changes = ((lane[1:] != lane[:-1]) & same).sum()
    dist = np.abs(np.diff(y))[same].sum() / 1000.0
    return float(changes / max(dist, 1e-9))


def summarise(hist: np.ndarray) -> dict:
    k = kinematics(hist)
    f, p = acc_spectrum(hist)
    return {"n": int(len(hist)), "speed_mean": float(k["speed"].mean()),
            "speed_pct": np.percentile(k["speed"], [10, 50, 90]).tolist(),
            "share_below_10_mps": float((k["speed"] < 10.0).mean()),
            "acc_std": float(k["acc"].std()), "jerk_std": float(k["jerk"].std()),
            "acc_lat_std": float(k["acc_lat"].std()), "acc_psd_f": f.tolist(), "acc_psd": p.tolist()}  # fmt: skip


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=Path, default=Path("training/data/sumo/train"))
    p.add_argument("--shared", type=Path, default=SHARED)
    p.add_argument("--out", type=Path, default=Path("models"))
    p.add_argument("--per-scene", type=int, default=3000, help="history samples drawn per SUMO scene")
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    sumo_parts, hw, lc = [], [], []
    for csv in sorted(a.scenes.glob("*.csv")):
        raw = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=(0, 5, 13, 17))
        hw.append(headways(raw[:, 3]))
        lc.append(lane_changes_per_km(raw[:, 0].astype(int), raw[:, 2].astype(int), raw[:, 1] * 0.3048))
        s = build_samples(read_ngsim_raw(csv), anchor_stride=25)
        sumo_parts.append(s.take(np.sort(rng.choice(len(s), min(len(s), a.per_scene), replace=False))))
    sumo = Samples.concat(sumo_parts)
    noisy = NoiseModel().apply(sumo, np.random.default_rng(1))[0]
    white = NoiseModel.white().apply(sumo, np.random.default_rng(1))[0]  # round 1's noise model
    us_dir = a.shared / "us101-0805-0835"
    us_scene = read_metric_dir(us_dir)
    us = build_samples(us_scene, anchor_stride=5)
    us_raw = np.concatenate([np.loadtxt(f, delimiter=",", skiprows=1, usecols=(11,))
                             for f in sorted(us_dir.glob("*.csv"))])  # fmt: skip
    i80 = i80_minute(a.shared)
    i80_raw = np.loadtxt(next((a.shared / "i80-1600-first-minute").glob("*.csv")), delimiter=",", usecols=(17,))
    # lanes of the US-101 files come from the lateral position (no Lane_ID): smooth it over 1 s first
    us_lane = lane_from_x(np.convolve(us_scene.x, np.ones(10) / 10, mode="same"))
    res = {
        "sumo_clean": {**summarise(sumo.ego), "lane_changes_per_veh_km": float(np.mean(lc)),
                       "headway_s_pct": np.percentile(np.concatenate(hw), [10, 50, 90]).tolist()},
        "sumo_noisy": summarise(noisy),
        "sumo_white_round1": summarise(white),
        "us101_real": {**summarise(us.ego),
                       "lane_changes_per_veh_km": lane_changes_per_km(us_scene.vid, us_lane, us_scene.y),
                       "headway_s_pct": np.percentile(headways(us_raw), [10, 50, 90]).tolist()},
        "i80_real_2hz": {**summarise(i80.ego),
                         "headway_s_pct": np.percentile(headways(i80_raw), [10, 50, 90]).tolist()},
        "noise_model": NoiseModel().__dict__,
    }  # fmt: skip
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "realism.json").write_text(json.dumps(res, indent=1))
    plot(res, {"sumo_clean": sumo.ego, "sumo_noisy": noisy, "us101_real": us.ego, "i80_real_2hz": i80.ego}, a.out)
    for k, v in res.items():
        if k != "noise_model":
            print(f"[realism] {k:17s} n {v['n']:6d} speed {v['speed_mean']:5.1f} m/s "
                  f"({100 * v['share_below_10_mps']:.0f} % < 10), acc std {v['acc_std']:.2f}, "
                  f"jerk std {v['jerk_std']:.2f}, lat acc std {v['acc_lat_std']:.2f}, headway p10/50/90 "
                  f"{v.get('headway_s_pct', '-')}, LC/veh-km {v.get('lane_changes_per_veh_km', '-')}")  # fmt: skip


def plot(res: dict, hists: dict[str, np.ndarray], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(17, 3.8))
    for name, h in hists.items():
        k = kinematics(h)
        ax[0].hist(k["speed"], bins=np.linspace(0, 40, 41), density=True, histtype="step", label=name)
        ax[1].hist(k["acc"], bins=np.linspace(-6, 6, 61), density=True, histtype="step", label=name)
        ax[2].hist(k["jerk"], bins=np.linspace(-30, 30, 61), density=True, histtype="step", label=name)
        ax[3].semilogy(res[name]["acc_psd_f"], res[name]["acc_psd"], marker=".", label=name)
    for a_, t in zip(ax, ["speed (m/s)", "longitudinal acceleration (m/s²)", "jerk (m/s³)",
                          "acceleration spectrum (Hz)"], strict=True):  # fmt: skip
        a_.set_xlabel(t)
        a_.legend(fontsize=7)
        a_.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "realism.png", dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
