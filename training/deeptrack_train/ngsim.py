"""Readers for NGSIM-style trajectory files.

Every reader returns a `Scene`: one row per observation, in METRES and SECONDS, in the road frame used
everywhere in this project (and by the daemon's ingest API):

    x  lateral position of the front bumper from the left road edge (NGSIM Local_X)
    y  position along the direction of travel (NGSIM Local_Y)
    lane  1 = leftmost lane (NGSIM Lane_ID)

Formats:
  * raw NGSIM, 18 columns (feet, 10 Hz), whitespace or comma separated, with or without header;
  * the per-vehicle metric CSV directory (`shared/data/ngsim-real/us101-0805-0835`): metres, no Lane_ID
    (derived from x with 3.66 m lanes), Frame_ID restarts per period (ordered by Global_Time);
  * the 2 Hz smoothed I-80 minute: raw 18 columns without header; each vehicle has its own phase, the
    dataset builder interpolates onto the 0.2 s grid like the daemon does;
  * the I-80 car-following pairs (`read_i80_pairs`): follower and leader per row, metres, 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FT_PER_M = 1.0 / 0.3048
M_PER_FT = 0.3048
LANE_W_M = 3.66

NGSIM_COLUMNS = [
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y", "Global_X",
    "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID", "Preceding",
    "Following", "Space_Headway", "Time_Headway",
]  # fmt: skip


@dataclass
class Scene:
    """Observations of one recording, sorted by (vid, t)."""

    vid: np.ndarray  # int64
    t: np.ndarray  # float64 seconds (scene time: 0 = first observation of the file)
    x: np.ndarray  # float64 m lateral
    y: np.ndarray  # float64 m longitudinal
    lane: np.ndarray  # int64, 1 = leftmost
    name: str = ""
    t0_ms: int = 0  # Global_Time (ms) of t = 0

    def __post_init__(self) -> None:
        order = np.lexsort((self.t, self.vid))
        for k in ("vid", "t", "x", "y", "lane"):
            setattr(self, k, np.asarray(getattr(self, k))[order])

    def __len__(self) -> int:
        return len(self.vid)

    def tracks(self) -> dict[int, slice]:
        """vid -> slice of its rows."""
        ids, start, counts = np.unique(self.vid, return_index=True, return_counts=True)
        return {int(i): slice(int(s), int(s + c)) for i, s, c in zip(ids, start, counts, strict=True)}

    def subset(self, mask: np.ndarray) -> Scene:
        return Scene(self.vid[mask], self.t[mask], self.x[mask], self.y[mask], self.lane[mask],
                     self.name, self.t0_ms)  # fmt: skip


def lane_from_x(x_m: np.ndarray, lane_w: float = LANE_W_M, n_lanes: int = 8) -> np.ndarray:
    """Lane_ID (1 = leftmost) from the lateral position, for files without Lane_ID.

    The daemon's rule (src/ingest lane_from_x): the number of inner lane edges k * lane_w at or left of
    x, plus one; so x exactly on an edge is in the lane to its right, where floor(x / lane_w) can fall
    an ulp short. tests/fixtures/lanes.json pins both sides to the same lanes.
    """
    inner = np.arange(1, n_lanes) * lane_w
    return np.searchsorted(inner, np.asarray(x_m), side="right").astype(np.int64) + 1


def _load_table(path: Path, usecols: tuple[int, ...] | None = None) -> np.ndarray:
    with open(path) as f:
        first = f.readline()
    delim = "," if "," in first else None
    skip = 1 if any(c.isalpha() for c in first) else 0
    return np.loadtxt(path, delimiter=delim, skiprows=skip, ndmin=2, usecols=usecols)


def read_ngsim_raw(path: str | Path) -> Scene:
    """Raw NGSIM: 18 columns, feet, whitespace or comma separated, optional header row."""
    path = Path(path)
    a = _load_table(path)
    if a.shape[1] != 18:
        raise ValueError(f"{path}: expected 18 NGSIM columns, found {a.shape[1]}")
    gt = a[:, 3].astype(np.int64)
    t0 = int(gt.min())
    return Scene(
        vid=a[:, 0].astype(np.int64),
        t=(gt - t0) / 1000.0,
        x=a[:, 4] * M_PER_FT,
        y=a[:, 5] * M_PER_FT,
        lane=a[:, 13].astype(np.int64),
        name=path.stem,
        t0_ms=t0,
    )


def read_metric_dir(path: str | Path) -> Scene:
    """The per-vehicle metric CSV directory (12 columns, metres, no Lane_ID)."""
    path = Path(path)
    files = sorted(path.glob("*.csv"))
    if not files:
        raise ValueError(f"{path}: no .csv files")
    parts = []
    for f in files:
        try:
            parts.append(_load_table(f, usecols=(0, 1, 2, 3, 4, 5)))
        except (ValueError, IndexError) as e:
            raise ValueError(f"{f}: not a per-vehicle metric NGSIM file ({e})") from e
    a = np.concatenate(parts)
    gt = a[:, 3].astype(np.int64)
    t0 = int(gt.min())
    x = a[:, 4]
    # Vehicle_ID repeats across the 15-minute periods: split an id whose rows are more than 10 s apart
    vid = a[:, 0].astype(np.int64)
    order = np.lexsort((gt, vid))
    vid_s, gt_s = vid[order], gt[order]
    new_track = np.ones(len(vid_s), dtype=bool)
    new_track[1:] = (vid_s[1:] != vid_s[:-1]) | (gt_s[1:] - gt_s[:-1] > 10_000)
    seg = np.cumsum(new_track) - 1
    uniq = np.empty(len(vid), dtype=np.int64)
    uniq[order] = seg
    # keep the original ids unless one of them had to be split
    ids = vid if len(np.unique(uniq)) == len(np.unique(vid)) else vid * 1000 + uniq
    y = a[:, 5]
    if on_feet_grid(x, y, WRONG_M_PER_FT) and not on_feet_grid(x, y, M_PER_FT):
        # metres made with 0.3084 m a foot (the shared US-101 files): every length 1.18 % too large
        x, y = x * (M_PER_FT / WRONG_M_PER_FT), y * (M_PER_FT / WRONG_M_PER_FT)
    return Scene(vid=ids, t=(gt - t0) / 1000.0, x=x, y=y, lane=lane_from_x(x), name=path.name,
                 t0_ms=t0)  # fmt: skip


# The factor some published NGSIM metric files used for feet (the daemon's reader finds it the same
# way: src/recording/mod.rs).
WRONG_M_PER_FT = 0.3084


def on_feet_grid(x: np.ndarray, y: np.ndarray, m_per_ft: float) -> bool:
    """Every position divided by `m_per_ft` lands on NGSIM's raw 0.001 ft grid."""
    v = np.concatenate([x, y]) / m_per_ft * 1000.0
    return len(v) > 0 and bool(np.all(np.abs(v - np.round(v)) < 1e-3))


def read_any(path: str | Path) -> Scene:
    """Detects the format: a directory is the metric per-vehicle format, a file raw NGSIM."""
    path = Path(path)
    if path.is_dir():
        return read_metric_dir(path)
    return read_ngsim_raw(path)


@dataclass
class PairsScene:
    """The I-80 car-following pairs as one scene, and which of its tracks may be egos."""

    scene: Scene
    followers: set[int]  # track ids of follower rows (measured x); leader-only tracks are neighbours


def read_i80_pairs(path: str | Path, gap_s: float = 0.3) -> PairsScene:
    """`shared/data/ngsim-real/i80-0400-0415-car-following/pairs.csv.gz`: metres, 10 Hz, lanes 1-3.

    Every row is a follower (local_x, local_y, lane_id) and its leader (preceding, preceding_local_y;
    the leader's local_x is not given: it is in the follower's lane, so it takes the follower's x).
    frame_id is common to all pairs, so the pairs are one scene and each other's neighbours. A vehicle
    is kept once per frame: as a follower where it is one somewhere (its own x), else as a leader.
    Its rows are split into tracks where the source changes or frames are more than `gap_s` apart,
    so no track joins a measured x to a borrowed one; only follower tracks are egos.
    """
    import csv
    import gzip

    frames_per_s = 10  # frame_id counts the recording's 0.1 s frames
    rows: dict[tuple[int, int], tuple[float, float, int, bool]] = {}
    with gzip.open(path, "rt") as f:
        for r in csv.DictReader(f):
            frame, lane, x = int(float(r["frame_id"])), int(r["lane_id"]), float(r["local_x"])
            rows[(int(r["vehicle_id"]), frame)] = (x, float(r["local_y"]), lane, True)
            key = (int(r["preceding"]), frame)
            if key not in rows or not rows[key][3]:
                rows[key] = (x, float(r["preceding_local_y"]), lane, False)
    keys = sorted(rows)
    vid = np.array([k[0] for k in keys], np.int64)
    frame = np.array([k[1] for k in keys], np.int64)
    x, y, lane, own = (np.array([rows[k][i] for k in keys]) for i in range(4))
    new = np.ones(len(keys), bool)
    new[1:] = (vid[1:] != vid[:-1]) | (own[1:] != own[:-1]) | (frame[1:] - frame[:-1] > round(gap_s * frames_per_s))
    track = np.cumsum(new) - 1
    sc = Scene(vid=track, t=frame / frames_per_s, x=x, y=y, lane=lane.astype(np.int64), name=Path(path).name)
    return PairsScene(sc, set(np.unique(track[own.astype(bool)]).tolist()))
