"""How the predicted uncertainty depends on the neighbour grid (the model card's "Why strata").

1. Per number of neighbours in the grid, on the real sets: samples, median longitudinal sigma at 1 s,
   RMSE at 1 s, share inside the 95 % ellipse at 1..5 s.
2. A stress test: every US-101 validation / p2 grid filled with copies of the ego's own history at ten
   slots (same lane 2 and 4 cells ahead and behind, both side lanes at -3, 0, +3 cells), a dense platoon
   driving exactly like the ego; the truths are unchanged. Not used for calibration.

    python -m deeptrack_train.stress training/runs/final.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from .data import Samples
from .evaluate import HORIZON_IDX, SHARED, i80_minute, metrics, predict, us101_periods
from .finetune import us101_p1_split
from .interface import IFACE
from .ngsim import LANE_W_M
from .train import load_ckpt

COPY_SLOTS = [(1, 2), (1, 4), (1, 8), (1, 10), (0, 3), (0, 6), (0, 9), (2, 3), (2, 6), (2, 9)]  # (lane, cell)


def with_platoon(s: Samples) -> Samples:
    """`s` with every grid replaced by copies of the ego's history at COPY_SLOTS."""
    n, k = len(s), len(COPY_SLOTS)
    centre = IFACE.grid_cells // 2
    offs = np.array([((lane - 1) * LANE_W_M, (cell - centre) * IFACE.cell_m) for lane, cell in COPY_SLOTS], np.float32)
    nbr = (s.ego[:, None] + offs[None, :, None, :]).reshape(n * k, IFACE.hist_len, 2)
    slot = np.tile([lane * IFACE.grid_cells + cell for lane, cell in COPY_SLOTS], n).astype(np.int64)
    return Samples(ego=s.ego, fut=s.fut, ptr=np.arange(n + 1, dtype=np.int64) * k, nbr=nbr, slot=slot,
                   vid=s.vid, t0=s.t0, origin=s.origin)  # fmt: skip


def fmt(v) -> str:
    return " / ".join(f"{x:.3f}" for x in v)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", type=Path)
    p.add_argument("--shared", type=Path, default=SHARED)
    a = p.parse_args(argv)
    torch.set_num_threads(2)
    model, _ = load_ckpt(a.ckpt)
    p1val = us101_p1_split(a.shared)["val"]
    p2 = us101_periods(a.shared)["us101_p2"]
    print("| set | neighbours | n | median sigma_lon 1 s (m) | RMSE 1 s (m) | inside 95 % 1-5 s |")
    print("|---|---|---|---|---|---|")
    for name, s in (("us101_p1 val", p1val), ("us101_p2", p2), ("i80_2hz", i80_minute(a.shared))):
        pred, _, fut, _ = predict(model, s, None)
        nb = np.diff(s.ptr)
        for lo, hi in ((0, 1), (1, 2), (2, 3), (3, 5), (5, 8), (8, 10_000)):
            m = (nb >= lo) & (nb < hi)
            if m.sum() < 100:
                continue
            r = metrics(pred[m][..., :2], fut[m], pred[m])
            label = f"{lo}" if hi == lo + 1 else (f"{lo}+" if hi == 10_000 else f"{lo}-{hi - 1}")
            print(f"| {name} | {label} | {m.sum()} | {np.median(pred[m][:, HORIZON_IDX[0], 3]):.2f} | "
                  f"{r['rmse_m'][0]:.2f} | {fmt(r['inside_95'])} |")  # fmt: skip
    print("\n| set | grid | RMSE 1-5 s (m) | inside 95 % 1-5 s |\n|---|---|---|---|")
    for name, s in (("us101_p1 val", p1val), ("us101_p2", p2)):
        for grid, ss in (("as recorded", s), ("platoon copies", with_platoon(s))):
            pred, _, fut, _ = predict(model, ss, None)
            r = metrics(pred[..., :2], fut, pred)
            print(f"| {name} | {grid} | {fmt(r['rmse_m'])} | {fmt(r['inside_95'])} |")


if __name__ == "__main__":
    main()
