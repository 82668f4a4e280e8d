"""Fine-tuning on the real NGSIM fragments, evaluated on held-out real vehicles.

The US-101 vehicles are split by id (70/10/20, seed 0); the 2 Hz I-80 minute goes to training. The
SUMO-trained model and its fine-tuned copy are then compared on the US-101 test vehicles (and on the
SUMO test split, to see what fine-tuning costs there).

    python -m deeptrack_train.finetune --base training/runs/deeptrack/best.pt --out training/runs/finetune
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .data import NoiseModel, Samples, build_samples, split_vids
from .evaluate import evaluate_dataset
from .ngsim import read_metric_dir, read_ngsim_raw
from .train import TrainConfig, load_ckpt, train

SHARED = Path("../shared/data/ngsim-real")


def build_real_cache(out: Path, shared: Path = SHARED) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    us = read_metric_dir(shared / "us101-0805-0835")
    sp = split_vids(us.vid, seed=0)
    parts = {k: build_samples(us, anchor_stride=1, vids=v) for k, v in sp.items()}
    i80 = read_ngsim_raw(next((shared / "i80-1600-first-minute").glob("*.csv")))
    parts["train"] = Samples.concat([parts["train"], build_samples(i80, anchor_stride=1)])
    for k, s in parts.items():
        s.save(out / f"{k}.npz")
    return {k: len(s) for k, s in parts.items()}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--base", default="training/runs/deeptrack/best.pt")
    p.add_argument("--out", type=Path, default=Path("training/runs/finetune"))
    p.add_argument("--sumo-test", type=Path, default=Path("training/data/cache/test.npz"))
    p.add_argument("--epochs-mse", type=int, default=2)
    p.add_argument("--epochs-nll", type=int, default=3)
    p.add_argument("--lr", type=float, default=2e-4)
    a = p.parse_args(argv)
    cache = a.out / "cache"
    sizes = build_real_cache(cache)
    print(f"[finetune] real samples: {sizes}")
    cfg = TrainConfig(model="deeptrack", data=str(cache), out=str(a.out / "run"), epochs_mse=a.epochs_mse,
                      epochs_nll=a.epochs_nll, lr=a.lr, lr_decay=0.7, max_val=0, patience=2, init=a.base,
                      noise_x=0.0, noise_y=0.0)  # fmt: skip
    train(cfg)
    base, _ = load_ckpt(a.base)
    tuned, _ = load_ckpt(a.out / "run" / "best.pt")
    test = Samples.load(cache / "test.npz")
    res = {"real_samples": sizes, "us101_test_vehicles": evaluate_dataset(test, {"base": base, "finetuned": tuned},
                                                                            None)}  # fmt: skip
    st = Samples.load(a.sumo_test)
    st = st.take(np.sort(np.random.default_rng(0).choice(len(st), min(len(st), 30_000), replace=False)))
    res["sumo_test_30k"] = evaluate_dataset(st, {"base": base, "finetuned": tuned}, NoiseModel())
    (a.out / "finetune.json").write_text(json.dumps(res, indent=1))
    for ds in ("us101_test_vehicles", "sumo_test_30k"):
        for name, r in res[ds]["models"].items():
            print(f"[finetune] {ds:20s} {name:10s} RMSE " + " ".join(f"{x:.2f}" for x in r["rmse_m"]))


if __name__ == "__main__":
    main()
