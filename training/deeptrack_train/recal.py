"""Re-estimates a checkpoint's BatchNorm statistics (see train.recalibrate_bn) and saves a copy.

    python -m deeptrack_train.recal training/runs/deeptrack/best.pt training/runs/deeptrack/final.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from .data import Samples
from .train import evaluate_loss, load_ckpt, make_noise, recalibrate_bn


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("ckpt", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--data", type=Path, default=Path("training/data/cache"))
    p.add_argument("--batches", type=int, default=200)
    a = p.parse_args(argv)
    torch.set_num_threads(2)
    model, ck = load_ckpt(a.ckpt)
    tr, va = Samples.load(a.data / "train.npz"), Samples.load(a.data / "val.npz")
    va = va.take(torch.arange(0, len(va), 4).numpy())
    noise = make_noise(ck["train_config"].get("noise", "tracker"))
    before = evaluate_loss(model, va, noise)
    recalibrate_bn(model, tr, noise, a.batches)
    after = evaluate_loss(model, va, noise)
    print(f"[recal] val before {before}, after {after}")
    ck["state_dict"] = model.state_dict()
    ck["bn_recalibrated"] = {"batches": a.batches, "val_before": before, "val_after": after}
    torch.save(ck, a.out)


if __name__ == "__main__":
    main()
