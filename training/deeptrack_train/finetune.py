"""Fine-tuning on the real US-101 fragments of the first recording period, mixed with SUMO.

Documented split (the real data is never trained on outside it):
  * `us101_p1` (vehicles entering 08:05-08:20): by vehicle id 80/20 (seed 0) into fine-tuning and
    validation (model selection here, and the sigma calibration of `calibrate.py`);
  * `us101_p2` (08:20-08:35) and the I-80 minute: test only, never read here.

SUMO-trained drivers accelerate into an empty grid; the fragments hold ~13 % of the scene's vehicles,
so their grids are nearly empty while real traffic keeps its speed. Real batches (as recorded) and SUMO
batches (with the tracker noise model) alternate, `sumo_share` of them SUMO, so the model learns real
longitudinal behaviour without forgetting the simulated layouts; MSE on the means, BatchNorm statistics
frozen (eval mode) so the SUMO-fitted normalisation is kept. Selection: the lowest sum of the two
validation RMSEs (US-101 p1 val, SUMO val), checked every `eval_every` steps.

    python -m deeptrack_train.finetune --base training/runs/dt/best.pt --out training/runs/ft
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .data import NoiseModel, Samples, build_samples, split_vids, to_batch
from .evaluate import SHARED, us101_p1_vehicles
from .model import mse_loss, nll_loss
from .ngsim import read_metric_dir
from .train import evaluate_loss, load_ckpt, save_ckpt


@dataclass
class FinetuneConfig:
    base: str = "training/runs/dt/best.pt"
    out: str = "training/runs/ft"
    sumo: str = "training/data/cache"
    shared: str = str(SHARED)
    steps: int = 3000
    batch: int = 128
    lr: float = 2e-4
    sumo_share: float = 0.5
    eval_every: int = 250
    max_sumo_val: int = 20_000
    seed: int = 0
    threads: int = 1
    # "mse": the means (all weights); "nll_head": only the output layer, through sigma and rho (the
    # means detached), so the uncertainty learns real data's spread without moving the predictions
    loss: str = "mse"


def us101_p1_split(shared: Path = SHARED, seed: int = 0) -> dict[str, Samples]:
    """us101_p1 by vehicle: {"train": 80 %, "val": 20 %} at every 0.2 s anchor."""
    sc = read_metric_dir(shared / "us101-0805-0835")
    sp = split_vids(np.array(sorted(us101_p1_vehicles(sc))), seed, (0.8, 0.2, 0.0))
    return {k: build_samples(sc, anchor_stride=1, vids=sp[k]) for k in ("train", "val")}


def finetune(cfg: FinetuneConfig) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    real = us101_p1_split(Path(cfg.shared))
    sumo_tr = Samples.load(Path(cfg.sumo) / "train.npz")
    sumo_va = Samples.load(Path(cfg.sumo) / "val.npz")
    sumo_va = sumo_va.take(np.sort(np.random.default_rng(7).choice(len(sumo_va), cfg.max_sumo_val, replace=False)))
    model, ck = load_ckpt(cfg.base)
    noise = NoiseModel()
    head = cfg.loss == "nll_head"
    if head:
        for p_ in model.parameters():
            p_.requires_grad_(False)
        model.dec.op.requires_grad_(True)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    key = "nll" if head else "rmse"

    def score() -> dict:
        r, s = evaluate_loss(model, real["val"], None), evaluate_loss(model, sumo_va, noise)
        model.eval()
        return {f"real_val_{key}": r[key], f"sumo_val_{key}": s[key], "score": r[key] + s[key]}

    hist = [{"step": 0, **score()}]
    best = hist[0]["score"]
    save_ckpt(out / "best.pt", model, _as_train_cfg(ck), {"finetune": asdict(cfg), "history": hist})
    print(f"[finetune] {len(real['train'])} real / {len(sumo_tr)} SUMO training samples; start {hist[0]}", flush=True)
    t0 = time.time()
    model.eval()  # BatchNorm statistics stay as trained on SUMO
    for step in range(1, cfg.steps + 1):
        if rng.random() < cfg.sumo_share:
            b = to_batch(sumo_tr.take(np.sort(rng.choice(len(sumo_tr), cfg.batch, replace=False))), noise, rng)
        else:
            b = to_batch(real["train"].take(np.sort(rng.choice(len(real["train"]), cfg.batch, replace=False))),
                         None, rng)  # fmt: skip
        pred = model.forward_sparse(b["ego"], b["nbr"], b["nbr_index"])
        if head:
            loss = nll_loss(torch.cat([pred[..., :2].detach(), pred[..., 2:]], -1), b["fut"])
        else:
            loss = mse_loss(pred, b["fut"])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        if step % cfg.eval_every == 0:
            rec = {"step": step, **score(), "minutes": (time.time() - t0) / 60}
            hist.append(rec)
            print(f"[finetune] {json.dumps(rec)}", flush=True)
            if rec["score"] < best:
                best = rec["score"]
                save_ckpt(out / "best.pt", model, _as_train_cfg(ck), {"finetune": asdict(cfg), "history": hist})
    (out / "history.json").write_text(json.dumps(hist, indent=1))
    return {"checkpoint": str(out / "best.pt"), "history": hist}


def _as_train_cfg(ck: dict):
    from .train import TrainConfig

    return TrainConfig(**{k: v for k, v in ck["train_config"].items() if k in TrainConfig.__dataclass_fields__})


def main(argv=None) -> None:
    from dataclasses import fields

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(FinetuneConfig):
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    r = finetune(FinetuneConfig(**vars(p.parse_args(argv))))
    best = min(r["history"], key=lambda h: h["score"])
    print(f"[finetune] best at step {best['step']}: {best} -> {r['checkpoint']}")


if __name__ == "__main__":
    main()
