"""Dataset builder (CS-LSTM conventions) and batching.

For every vehicle and every anchor time t0 = k * dt (scene time) where the vehicle's track covers
[t0 - 3 s, t0 + 5 s]:

  * ego history: 16 points at t0-3.0 .. t0, linearly interpolated from the raw rows;
  * future: 25 points at t0+0.2 .. t0+5.0;
  * neighbours: vehicles present at t0 in the ego's lane or the lanes left/right of it with
    |dy| < 90 ft, whose track covers [t0 - 3 s, t0] (others are left out, as in CS-LSTM);
    slot = (lane_n - lane_e + 1) * 13 + floor((dy + 90 ft) / 15 ft + 0.5); the ego's own cell (19) is
    never filled; when two vehicles fall in one cell, the one nearest the cell centre wins (ties: the
    smaller dy, then the smaller id);
  * everything relative to the ego's position at t0; x lateral, y longitudinal, metres.

The lane of a vehicle at a time is the Lane_ID of its latest row at or before that time. The daemon
(`src/grid.rs`) implements exactly this; `tests/fixtures/parity.json` holds both sides to it.

The measurement-noise model of a roadside tracker is applied when batches are drawn (`NoiseModel`),
not baked into the cached samples, so every epoch sees fresh noise and evaluation uses a fixed seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .interface import IFACE, Interface
from .ngsim import Scene


@dataclass
class Resampled:
    """Every vehicle's positions on the dt grid g = t / dt, packed: rows off[i] .. off[i+1]-1."""

    vids: np.ndarray  # [V] vehicle ids
    g0: np.ndarray  # [V] first grid index covered
    g1: np.ndarray  # [V] last grid index covered
    off: np.ndarray  # [V+1]
    xy: np.ndarray  # [P, 2] float64 (x lateral, y longitudinal)
    lane: np.ndarray  # [P] int64
    g: np.ndarray  # [P] grid index of each row
    veh: np.ndarray  # [P] vehicle index of each row

    def row(self, v: np.ndarray, g: np.ndarray) -> np.ndarray:
        return self.off[v] + (g - self.g0[v])


def resample(scene: Scene, iface: Interface = IFACE) -> Resampled:
    """Linear interpolation of each track onto the times g * dt that it covers."""
    dt, eps = iface.dt_s, iface.time_eps_s
    vids, g0s, g1s, xys, lanes, gs = [], [], [], [], [], []
    for vid, sl in scene.tracks().items():
        t = scene.t[sl]
        if len(t) == 0:
            continue
        keep = np.concatenate([[True], np.diff(t) > 0])  # drop duplicate timestamps
        t, x, y, ln = t[keep], scene.x[sl][keep], scene.y[sl][keep], scene.lane[sl][keep]
        ga = int(np.ceil((t[0] - eps) / dt))
        gb = int(np.floor((t[-1] + eps) / dt))
        if gb < ga:
            continue
        g = np.arange(ga, gb + 1)
        tq = g * dt
        xq = np.interp(tq, t, x)
        yq = np.interp(tq, t, y)
        # a sample within eps of a grid time is taken exactly (the daemon does the same, so that an
        # ulp between a tick time and a sample time never moves a vehicle across a cell boundary)
        j = np.clip(np.searchsorted(t, tq), 0, len(t) - 1)
        for k in (j, np.clip(j - 1, 0, len(t) - 1)):
            hit = np.abs(t[k] - tq) <= eps
            xq[hit], yq[hit] = x[k][hit], y[k][hit]
        li = np.clip(np.searchsorted(t, tq + eps, side="right") - 1, 0, len(t) - 1)
        vids.append(vid)
        g0s.append(ga)
        g1s.append(gb)
        xys.append(np.stack([xq, yq], 1))
        lanes.append(ln[li])
        gs.append(g)
    counts = np.array([len(g) for g in gs], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum(counts)])
    return Resampled(
        vids=np.array(vids, dtype=np.int64),
        g0=np.array(g0s, dtype=np.int64),
        g1=np.array(g1s, dtype=np.int64),
        off=off,
        xy=np.concatenate(xys) if xys else np.zeros((0, 2)),
        lane=np.concatenate(lanes).astype(np.int64) if lanes else np.zeros(0, np.int64),
        g=np.concatenate(gs) if gs else np.zeros(0, np.int64),
        veh=np.repeat(np.arange(len(vids)), counts),
    )


def grid_slots(
    ego_xy: np.ndarray, ego_lane: int, xy: np.ndarray, lane: np.ndarray, ids: np.ndarray,
    iface: Interface = IFACE,
) -> dict[int, int]:  # fmt: skip
    """Slot -> index into the candidates, for one ego at one time (the reference implementation).

    Candidates are the vehicles present at t0 (the ego excluded) with 3 s of history.
    """
    dy = xy[:, 1] - ego_xy[1]
    dl = lane - ego_lane
    ok = (np.abs(dl) <= 1) & (np.abs(dy) < iface.half_range_m)
    cell = np.floor((dy + iface.half_range_m) / iface.cell_m + 0.5).astype(np.int64)
    slot = (dl + 1) * iface.grid_cells + cell
    ok &= slot != iface.ego_slot
    best: dict[int, tuple] = {}
    for i in np.flatnonzero(ok):
        centre = (cell[i] * iface.cell_m) - iface.half_range_m
        key = (abs(dy[i] - centre), dy[i], str(ids[i]))
        s = int(slot[i])
        if s not in best or key < best[s][0]:
            best[s] = (key, int(i))
    return {s: v[1] for s, v in best.items()}


@dataclass
class Samples:
    """Samples in CSR form: sample i owns neighbour rows ptr[i] .. ptr[i+1]-1."""

    ego: np.ndarray  # [N, 16, 2] float32, relative to ego at t0
    fut: np.ndarray  # [N, 25, 2] float32
    ptr: np.ndarray  # [N+1] int64
    nbr: np.ndarray  # [M, 16, 2] float32
    slot: np.ndarray  # [M] int64
    vid: np.ndarray  # [N] int64
    t0: np.ndarray  # [N] float64 scene time of the anchor
    origin: np.ndarray  # [N, 2] float64 absolute ego position at t0

    def __len__(self) -> int:
        return len(self.ego)

    def save(self, path: Path) -> None:
        np.savez(path, **self.__dict__)

    @staticmethod
    def load(path: Path) -> Samples:
        with np.load(path) as z:
            return Samples(**{k: z[k] for k in z.files})

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        parts = [p for p in parts if len(p)]
        ptr = [np.zeros(1, np.int64)]
        base = 0
        for p in parts:
            ptr.append(p.ptr[1:] + base)
            base += p.ptr[-1]
        cat = {k: np.concatenate([getattr(p, k) for p in parts]) for k in
               ("ego", "fut", "nbr", "slot", "vid", "t0", "origin")}  # fmt: skip
        return Samples(ptr=np.concatenate(ptr), **cat)

    def take(self, idx: np.ndarray) -> Samples:
        idx = np.asarray(idx)
        counts = self.ptr[idx + 1] - self.ptr[idx]
        starts = np.repeat(self.ptr[idx] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        rows = starts + np.arange(counts.sum())
        return Samples(
            ego=self.ego[idx], fut=self.fut[idx], ptr=np.concatenate([[0], np.cumsum(counts)]),
            nbr=self.nbr[rows], slot=self.slot[rows], vid=self.vid[idx], t0=self.t0[idx],
            origin=self.origin[idx],
        )  # fmt: skip


def build_samples(
    scene: Scene, iface: Interface = IFACE, anchor_stride: int = 1, vids: set[int] | None = None,
) -> Samples:  # fmt: skip
    """All samples of a scene (egos restricted to `vids` if given; neighbours are always everyone).

    Anchors are the grid times g with g % anchor_stride == 0, so strided anchors stay aligned to
    absolute sensor time as the daemon's ticks are.
    """
    r = resample(scene, iface)
    H, F = iface.hist_len, iface.fut_len
    order = np.argsort(r.g, kind="stable")
    g_sorted = r.g[order]
    frames, starts = np.unique(g_sorted, return_index=True)
    ends = np.append(starts[1:], len(order))
    ego_l, fut_l, nbr_l, slot_l, cnt_l, vid_l, t0_l, org_l = [], [], [], [], [], [], [], []
    hist_off = np.arange(-(H - 1), 1)
    fut_off = np.arange(1, F + 1)
    allowed = None if vids is None else np.isin(r.vids, list(vids))
    for g, s, e in zip(frames, starts, ends, strict=True):
        if g % anchor_stride:
            continue
        rows = order[s:e]
        veh = r.veh[rows]
        has_hist = g - (H - 1) >= r.g0[veh]
        is_ego = has_hist & (g + F <= r.g1[veh])
        if allowed is not None:
            is_ego &= allowed[veh]
        if not is_ego.any():
            continue
        cand = rows[has_hist]
        cveh = r.veh[cand]
        cxy, clane, cid = r.xy[cand], r.lane[cand], r.vids[cveh]
        for k in np.flatnonzero(is_ego):
            row, v = rows[k], veh[k]
            o = r.xy[row]
            others = cveh != v
            slots = grid_slots(o, int(r.lane[row]), cxy[others], clane[others], cid[others], iface)
            ego_l.append(r.xy[row + hist_off] - o)
            fut_l.append(r.xy[row + fut_off] - o)
            org_l.append(o)
            vid_l.append(r.vids[v])
            t0_l.append(g * iface.dt_s)
            oth_idx = np.flatnonzero(others)
            for sl in sorted(slots):
                nrow = cand[oth_idx[slots[sl]]]
                nbr_l.append(r.xy[nrow + hist_off] - o)
                slot_l.append(sl)
            cnt_l.append(len(slots))
    n = len(ego_l)
    if n == 0:
        z = np.zeros
        return Samples(z((0, H, 2), np.float32), z((0, F, 2), np.float32), z(1, np.int64),
                       z((0, H, 2), np.float32), z(0, np.int64), z(0, np.int64), z(0), z((0, 2)))  # fmt: skip
    return Samples(
        ego=np.array(ego_l, np.float32),
        fut=np.array(fut_l, np.float32),
        ptr=np.concatenate([[0], np.cumsum(cnt_l)]).astype(np.int64),
        nbr=np.array(nbr_l, np.float32).reshape(-1, H, 2),
        slot=np.array(slot_l, np.int64),
        vid=np.array(vid_l, np.int64),
        t0=np.array(t0_l),
        origin=np.array(org_l),
    )


def split_vids(vids: np.ndarray, seed: int = 0, frac=(0.7, 0.1, 0.2)) -> dict[str, set[int]]:
    """Split by vehicle id, 70/10/20, reproducibly."""
    u = np.unique(vids)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(u)
    a = int(round(frac[0] * len(u)))
    b = a + int(round(frac[1] * len(u)))
    return {"train": set(perm[:a].tolist()), "val": set(perm[a:b].tolist()), "test": set(perm[b:].tolist())}


def smooth_drift(M: int, T: int, tau_s: float, rng: np.random.Generator, burn: int = 30) -> np.ndarray:
    """[M, T, 2] unit-variance second-order Gauss-Markov paths (two cascaded first-order filters with
    time constant tau_s, started `burn` steps early so the path is stationary at the first point)."""
    phi = float(np.exp(-IFACE.dt_s / tau_s))
    g = np.sqrt(1 - phi * phi)
    e = rng.standard_normal((M, T + burn, 2)).astype(np.float32)
    a = np.zeros((M, 2), np.float32)
    b = np.zeros((M, 2), np.float32)
    out = np.empty((M, T, 2), np.float32)
    for t in range(T + burn):
        a = phi * a + g * e[:, t]
        b = phi * b + g * a
        if t >= burn:
            out[:, t - burn] = b
    return out / np.float32(_cascade_std(phi))


def _cascade_std(phi: float) -> float:
    """Stationary standard deviation of b in a -> phi a + g e, b -> phi b + g a (g = sqrt(1 - phi^2)):
    Var b = g^2 sum_m phi^(2m) (2m + 1) = (1 + phi^2) / (1 - phi^2)."""
    return float(np.sqrt((1 + phi * phi) / (1 - phi * phi)))


@dataclass
class NoiseModel:
    """What a roadside tracker does to positions, applied to every observed history point (metres):

    * white jitter (`sigma_x`, `sigma_y`);
    * a drift correlated in time (second-order Gauss-Markov, `smooth_drift`: stationary `drift_x`,
      `drift_y`, time constant `drift_tau_s`): a tracker's (Kalman-filtered) error wanders smoothly, it
      is not independent from frame to frame;
    * irregular sample times: each point taken `N(0, time_jitter_s)` off its time stamp, i.e. an error
      of velocity x offset along the motion;
    * missed objects: a neighbour left out with `p_miss`, all of a sample's neighbours with
      `p_miss_all` (a sparse object list must not read as an empty road);
    * dropped samples (`p_drop` each) and short gaps (`p_gap` per history, 1 to `max_gap` points),
      filled by linear interpolation between the points around them, as the daemon's resampling does;
      the point at t0 is always observed (a vehicle is only predicted when its track covers t0).

    The future stays the true positions, expressed relative to the noisy position at t0 (what the
    daemon sees). `NoiseModel.white()` is the round-1 model (white jitter only)."""

    sigma_x: float = 0.01  # lateral
    sigma_y: float = 0.012  # longitudinal
    drift_x: float = 0.10
    drift_y: float = 0.30
    drift_tau_s: float = 1.5
    time_jitter_s: float = 0.0
    p_drop: float = 0.03
    p_gap: float = 0.05
    max_gap: int = 4
    p_miss: float = 0.10  # a neighbour the tracker does not report (occlusion, range)
    p_miss_all: float = 0.15  # a sample whose neighbours are all missing (sparse object lists)

    @staticmethod
    def white(sigma_x: float = 0.15, sigma_y: float = 0.30) -> NoiseModel:
        return NoiseModel(sigma_x, sigma_y, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0)

    def scaled(self, k: float) -> NoiseModel:
        """The same tracker with its position errors (white and drift) times k; k = 0 is a clean
        (lidar-grade) tracker that still drops samples and misses objects."""
        return replace(self, sigma_x=self.sigma_x * k, sigma_y=self.sigma_y * k,
                       drift_x=self.drift_x * k, drift_y=self.drift_y * k)  # fmt: skip

    def perturb(self, h: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """[M, T, 2] true histories -> noisy ones (same frame)."""
        M, T, _ = h.shape
        if M == 0:
            return h.copy()
        white = rng.standard_normal(h.shape).astype(np.float32) * np.array([self.sigma_x, self.sigma_y], np.float32)
        drift = np.zeros_like(h)
        if self.drift_x or self.drift_y:
            drift = smooth_drift(M, T, self.drift_tau_s, rng) * np.array([self.drift_x, self.drift_y], np.float32)
        out = h + white + drift
        if self.time_jitter_s:
            v = (h[:, -1:, :] - h[:, :1, :]) / ((T - 1) * IFACE.dt_s)
            out = out + v * rng.normal(0.0, self.time_jitter_s, (M, T, 1)).astype(np.float32)
        if self.p_drop or self.p_gap:
            keep = rng.random((M, T)) >= self.p_drop
            gap = np.flatnonzero(rng.random(M) < self.p_gap)
            if len(gap) and self.max_gap:
                ln = rng.integers(1, self.max_gap + 1, len(gap))
                st = rng.integers(0, T - 1, len(gap))
                for r, a, n in zip(gap, st, ln, strict=True):
                    keep[r, a:a + n] = False
            keep[:, -1] = True
            tt = np.arange(T, dtype=np.float32)
            for r in np.flatnonzero(~keep.all(1)):
                k = np.flatnonzero(keep[r])
                if len(k) < 2:
                    continue
                for c in range(2):
                    y = out[r, k, c]
                    out[r, :, c] = np.interp(tt, tt[k], y)
                    # before the first kept point the track was observed earlier (it is older than the
                    # window): extend the first kept segment instead of holding the value
                    lead = tt < tt[k[0]]
                    out[r, lead, c] = y[0] + (tt[lead] - tt[k[0]]) * (y[1] - y[0]) / (tt[k[1]] - tt[k[0]])
        return out

    def apply(self, s: Samples, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Noisy (ego, nbr, fut, seen): noise on every history point, re-referenced to the noisy ego at
        t0; `seen` [M] marks the neighbours the tracker reports (the others are missed).

        The future stays true positions, expressed relative to the noisy origin (what the daemon sees).
        """
        ego_n = self.perturb(s.ego, rng)
        n0 = ego_n[:, -1:, :]
        ego = ego_n - n0
        fut = s.fut - n0
        owner = np.repeat(np.arange(len(s)), np.diff(s.ptr))
        nbr = self.perturb(s.nbr, rng) - n0[owner]
        seen = rng.random(len(owner)) >= self.p_miss
        if self.p_miss_all:
            seen &= (rng.random(len(s)) >= self.p_miss_all)[owner]
        return ego, nbr, fut, seen


def to_batch(s: Samples, noise: NoiseModel | None, rng: np.random.Generator | None,
             iface: Interface = IFACE) -> dict[str, torch.Tensor]:  # fmt: skip
    """Sparse batch: ego [B,16,2], fut [B,25,2], nbr [M,16,2], nbr_index [M] = sample*39 + slot."""
    owner = np.repeat(np.arange(len(s)), np.diff(s.ptr))
    index = owner * iface.n_slots + s.slot
    if noise is not None:
        ego, nbr, fut, seen = noise.apply(s, rng)
        nbr, index = nbr[seen], index[seen]
    else:
        ego, nbr, fut = s.ego, s.nbr, s.fut
    return {
        "ego": torch.from_numpy(np.ascontiguousarray(ego)),
        "fut": torch.from_numpy(np.ascontiguousarray(fut)),
        "nbr": torch.from_numpy(np.ascontiguousarray(nbr)),
        "nbr_index": torch.from_numpy(index),
    }


def to_dense(s: Samples, iface: Interface = IFACE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exported model's inputs: ego [B,16,2], nbr [B,39,16,2], mask [B,39] (float32)."""
    B = len(s)
    nbr = np.zeros((B, iface.n_slots, iface.hist_len, 2), np.float32)
    mask = np.zeros((B, iface.n_slots), np.float32)
    owner = np.repeat(np.arange(B), np.diff(s.ptr))
    nbr[owner, s.slot] = s.nbr
    mask[owner, s.slot] = 1.0
    return s.ego.astype(np.float32), nbr, mask


def _scene_samples(args: tuple[Path, int]) -> Samples:
    from .ngsim import read_any

    path, stride = args
    return build_samples(read_any(path), anchor_stride=stride)


def build_plan_cache(dirs: dict[str, Path], out: Path, strides: dict[str, int], jobs: int = 1) -> dict:
    """Scenario split: every vehicle of every scene of `dirs[split]` goes to that split (no vehicle of
    a held-out scenario is ever trained on). Writes <split>.npz; returns per-split statistics."""
    from concurrent.futures import ProcessPoolExecutor

    out.mkdir(parents=True, exist_ok=True)
    stats = {}
    for name, d in dirs.items():
        paths = sorted(Path(d).glob("*.csv"))
        if not paths:
            raise SystemExit(f"no scene files in {d}")
        with ProcessPoolExecutor(jobs) as ex:
            parts = list(ex.map(_scene_samples, [(q, strides[name]) for q in paths]))
        for q, sp in zip(paths, parts, strict=True):
            print(f"[data] {name} {q.name}: {len(sp)} samples", flush=True)
        s = Samples.concat(parts)
        s.save(out / f"{name}.npz")
        stats[name] = {"n_samples": len(s), "scenes": [q.stem for q in paths], "anchor_stride": strides[name],
                       "mean_neighbours": float(np.diff(s.ptr).mean()) if len(s) else 0}  # fmt: skip
    return stats


def _describe(paths: list[Path]) -> list[dict]:
    import json

    return [{"file": q.name, "bytes": q.stat().st_size,
             "config": json.loads(q.with_suffix(".json").read_text()) if q.with_suffix(".json").exists()
             else None} for q in paths]  # fmt: skip


def main(argv=None) -> None:
    """python -m deeptrack_train.data --plans training/data/sumo --out training/data/cache"""
    import argparse
    import json

    p = argparse.ArgumentParser(description="Build the train/val/test sample cache from NGSIM-format scenes")
    p.add_argument("--plans", type=Path, default=Path("training/data/sumo"),
                   help="a folder with train/, val/ and test/ scene folders (scenario split)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("training/data/cache"))
    p.add_argument("--train-stride", type=int, default=10, help="training anchors every k * 0.2 s")
    p.add_argument("--eval-stride", type=int, default=5, help="val/test anchors every k * 0.2 s")
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args(argv)
    dirs = {k: a.plans / k for k in ("train", "val", "test")}
    strides = {"train": a.train_stride, "val": a.eval_stride, "test": a.eval_stride}
    stats = build_plan_cache(dirs, a.out, strides, a.jobs)
    desc = {
        "scenes": {k: _describe(sorted(d.glob("*.csv"))) for k, d in dirs.items()},
        "split": "by scenario: train and val are different seeds of the six training layout families "
                 "(Krauss, IDM, W99, ACC); test is the interchange family with EIDM and CACC drivers, "
                 "never used in training (sumo_scenes.PLANS)",
        "interface": IFACE.metadata(),
        "stats": stats,
    }  # fmt: skip
    (a.out / "description.json").write_text(json.dumps(desc, indent=1))
    print(json.dumps({k: v["n_samples"] for k, v in stats.items()}))


if __name__ == "__main__":
    main()
