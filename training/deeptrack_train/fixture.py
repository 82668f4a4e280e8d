"""The train/serve parity fixture: a short NGSIM-format scene, the exact model inputs the Python builder
makes for a set of (vehicle, anchor) pairs, and the shipped model's outputs for them.

    python -m deeptrack_train.fixture --scene training/data/sumo/sumo_run006.csv --out tests/fixtures

The Rust daemon (`tests/parity.rs`, `tests/server.rs`) must reproduce the inputs from the same rows and
the outputs with tract; `training/tests/test_fixture.py` checks that the Python side still does.
`idm.json` holds the `idm` baseline's trajectories for samples of the same scene: the daemon's idm
expert (`src/kinematic/idm.rs`) must reproduce them from its own inputs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

import numpy as np

from .data import Samples, build_samples, resample, to_dense
from .interface import IFACE
from .ngsim import NGSIM_COLUMNS, read_ngsim_raw


def cut_scene(src: Path, dst: Path, t_from: float, dur: float, y_lo_ft: float, y_hi_ft: float) -> int:
    """Copies the rows of a time window and a stretch of road, NGSIM columns unchanged."""
    a = np.loadtxt(src, delimiter=",", skiprows=1)
    t = (a[:, 3] - a[:, 3].min()) / 1000.0
    keep = (t >= t_from) & (t < t_from + dur) & (a[:, 5] >= y_lo_ft) & (a[:, 5] < y_hi_ft)
    b = a[keep]
    fmt = ["%d", "%d", "%d", "%d"] + ["%.3f"] * 6 + ["%d", "%.3f", "%.3f", "%d", "%d", "%d", "%.3f", "%.2f"]
    with open(dst, "w") as f:
        f.write(",".join(NGSIM_COLUMNS) + "\n")
        np.savetxt(f, b, fmt=fmt, delimiter=",")
    return len(b)


def participants(scene) -> dict[str, list[int]]:
    """Vehicle id -> [first, last] tick (grid index) at which it has 3 s of history (is predicted)."""
    r = resample(scene)
    out = {}
    for v, vid in enumerate(r.vids):
        first, last = int(r.g0[v]) + IFACE.hist_len - 1, int(r.g1[v])
        if first <= last:
            out[str(int(vid))] = [first, last]
    return out


def pick_pairs(s: Samples, n: int, seed: int = 0) -> np.ndarray:
    """A spread of samples: the busiest grids, some with none, and random ones."""
    rng = np.random.default_rng(seed)
    cnt = np.diff(s.ptr)
    busy = list(np.argsort(-cnt, kind="stable")[: n // 3])
    empty = list(np.flatnonzero(cnt == 0)[: n // 6])
    rest = [i for i in rng.permutation(len(s)) if i not in busy and i not in empty][: n - len(busy) - len(empty)]
    return np.sort(np.array(busy + empty + rest, dtype=np.int64))


def build_fixture(scene_csv: Path, onnx_path: Path, out_json: Path, n_pairs: int = 40) -> dict:
    from .export import run_ort

    scene = read_ngsim_raw(scene_csv)
    s = build_samples(scene, anchor_stride=1)
    idx = pick_pairs(s, n_pairs)
    sub = s.take(idx)
    ego, nbr, mask = to_dense(sub)
    pred = run_ort(onnx_path, ego, nbr, mask)
    # rounded to 1e-5 m: far below the 1e-4 parity tolerance, and it keeps the file small
    pairs = []
    for k in range(len(sub)):
        slots = np.flatnonzero(mask[k])
        pairs.append({
            "id": str(int(sub.vid[k])),
            "t0": float(sub.t0[k]),
            "tick": int(round(sub.t0[k] / IFACE.dt_s)),
            "origin": [float(sub.origin[k, 0]), float(sub.origin[k, 1])],
            "ego_hist": ego[k].round(5).tolist(),
            "nbr": {str(int(sl)): nbr[k, sl].round(5).tolist() for sl in slots},
            "future": sub.fut[k].round(5).tolist(),
            "pred": pred[k].round(6).tolist(),
        })  # fmt: skip
    # offline evaluation of the shipped model on every sample of the scene (no synthetic noise): the
    # replay of this scene through the daemon must score the same
    from .evaluate import metrics

    e_all, n_all, m_all = to_dense(s)
    p_all = run_ort(onnx_path, e_all, n_all, m_all).astype(np.float64)
    off = metrics(p_all[..., :2], s.fut.astype(np.float64), p_all)
    fx = {
        "offline_eval": {"n_samples": int(len(s)), **off},
        "description": "parity fixture: see training/deeptrack_train/fixture.py",
        "scene_csv": scene_csv.name,
        "time_origin": "t = (Global_Time - min Global_Time of the file) / 1000 s",
        "frame": "x = Local_X * 0.3048 m, y = Local_Y * 0.3048 m, lane = Lane_ID",
        "interface": IFACE.metadata(),
        "model_sha256": hashlib.sha256(onnx_path.read_bytes()).hexdigest(),
        "n_samples_in_scene": int(len(s)),
        "participants": participants(scene),
        "pairs": pairs,
    }
    out_json.write_text(json.dumps(fx))
    return fx


def build_idm_fixture(scene_csv: Path, out_json: Path, n_pairs: int = 60, seed: int = 0) -> dict:
    """The `idm` baseline on samples of the scene: most with a leader, a few without."""
    from .baselines import idm, leader_histories

    s = build_samples(read_ngsim_raw(scene_csv), anchor_stride=1)
    owner = np.repeat(np.arange(len(s)), np.diff(s.ptr))
    lead = leader_histories(len(s), owner, s.slot, s.nbr)
    has = ~np.isnan(lead[:, 0, 0])
    rng = np.random.default_rng(seed)
    idx = np.sort(np.concatenate([rng.permutation(np.flatnonzero(has))[: n_pairs - 5], np.flatnonzero(~has)[:5]]))
    out = idm(s.ego[idx], lead[idx])
    fx = {
        "description": "the idm baseline on the parity scene: see training/deeptrack_train/fixture.py",
        "scene_csv": scene_csv.name,
        "pairs": [
            {"id": str(int(s.vid[k])), "tick": int(round(s.t0[k] / IFACE.dt_s)), "leader": bool(has[k]),
             "idm": out[j].round(6).tolist()}
            for j, k in enumerate(idx)
        ],
    }  # fmt: skip
    out_json.write_text(json.dumps(fx))
    return fx


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scene", type=Path, default=None,
                   help="cut a new scene from this NGSIM-format file (default: keep tests/fixtures/parity_scene.csv)")
    p.add_argument("--onnx", type=Path, default=Path("models/deeptrack.onnx"))
    p.add_argument("--out", type=Path, default=Path("tests/fixtures"))
    p.add_argument("--from-s", type=float, default=750.0)
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--y-lo-ft", type=float, default=650.0)
    p.add_argument("--y-hi-ft", type=float, default=900.0)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    csv = a.out / "parity_scene.csv"
    if a.scene is not None:
        n = cut_scene(a.scene, csv, a.from_s, a.duration_s, a.y_lo_ft, a.y_hi_ft)
    else:
        n = len(csv.read_text().splitlines()) - 1
    fx = build_fixture(csv, a.onnx, a.out / "parity.json")
    ifx = build_idm_fixture(csv, a.out / "idm.json")
    n_veh = len(np.unique(read_ngsim_raw(csv).vid))
    print(f"[fixture] {csv}: {n} rows, {n_veh} vehicles; {len(fx['pairs'])} pairs of "
          f"{fx['n_samples_in_scene']} samples; idm: {len(ifx['pairs'])} pairs")  # fmt: skip


if __name__ == "__main__":
    main()
