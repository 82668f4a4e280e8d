"""Fine-tuning on real NGSIM traffic, mixed with SUMO.

Documented split (the real data is never trained on outside it):
  * `us101_p1` (vehicles entering 08:05-08:20): by vehicle id 80/20 (seed 0) into fine-tuning and
    validation (model selection here, and the sigma calibration of `calibrate.py`);
  * with `--i80-pairs true`, the I-80 car-following pairs (04:00-04:15, lanes 1-3; the shared README
    says which pairs were dropped so that they share no vehicle with the I-80 minute): by follower
    track 85/15 (seed 0) into fine-tuning and validation;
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
from .model import DeepTrackConfig, build_deeptrack, mse_loss, nll_loss
from .ngsim import read_i80_pairs, read_metric_dir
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
    i80_pairs: bool = False
    pairs_noise: bool = False
    # a range of tracker noise levels on the SUMO batches (issue 22: "including none"): a batch is clean
    # with `clean_share`, else its position errors are the noise model's times k, log(k) uniform in
    # +-log(noise_spread); the defaults are the one fixed noise model. The network is not told the
    # level (unless `add_noise_input`): it reads how clean its inputs are from the histories themselves.
    clean_share: float = 0.0
    noise_spread: float = 1.0
    # give the decoder the ego history's noise level (`model.noise_channels`): the base model gains the
    # two inputs with zero weights, so it starts out predicting exactly what the base predicts
    add_noise_input: bool = False
    # "mse": the means (all weights); "nll_head": only the output layer, through sigma and rho (the
    # means detached), so the uncertainty learns real data's spread without moving the predictions
    loss: str = "mse"


def us101_p1_split(shared: Path = SHARED, seed: int = 0) -> dict[str, Samples]:
    """us101_p1 by vehicle: {"train": 80 %, "val": 20 %} at every 0.2 s anchor."""
    sc = read_metric_dir(shared / "us101-0805-0835")
    sp = split_vids(np.array(sorted(us101_p1_vehicles(sc))), seed, (0.8, 0.2, 0.0))
    return {k: build_samples(sc, anchor_stride=1, vids=sp[k]) for k in ("train", "val")}


PAIRS = "i80-0400-0415-car-following/pairs.csv.gz"


def i80_pairs_split(shared: Path = SHARED, seed: int = 0) -> dict[str, Samples]:
    """The I-80 pairs by follower track: {"train": 85 %, "val": 15 %} at every 0.2 s anchor."""
    ps = read_i80_pairs(shared / PAIRS)
    sp = split_vids(np.array(sorted(ps.followers)), seed, (0.85, 0.15, 0.0))
    return {k: build_samples(ps.scene, anchor_stride=1, vids=sp[k]) for k in ("train", "val")}


@dataclass
class NoiseRange:
    """A noise model drawn per batch: clean (`base.scaled(0)`) with `clean_share`, else `base` scaled
    by k, log k uniform in +-log(spread). BatchNorm is frozen while fine-tuning, so a batch of one
    level trains as well as a mixed one."""

    base: NoiseModel
    clean_share: float = 0.0
    spread: float = 1.0

    def draw(self, rng: np.random.Generator) -> NoiseModel:
        if rng.random() < self.clean_share:
            return self.base.scaled(0.0)
        return self.base.scaled(float(np.exp(rng.uniform(-1.0, 1.0) * np.log(self.spread))))


@dataclass
class Source:
    """Training samples of one kind, the noise put on their histories, and the share of batches."""

    samples: Samples
    noise: NoiseModel | NoiseRange | None
    share: float


def real_split(cfg: FinetuneConfig) -> tuple[list[Source], dict[str, Samples]]:
    """The real training sources (batches in proportion to their sizes, `1 - sumo_share` of all) and
    one validation set per source ("val_<name>")."""
    parts = {"us101": us101_p1_split(Path(cfg.shared))}
    if cfg.i80_pairs:
        parts["i80pairs"] = i80_pairs_split(Path(cfg.shared))
    n = sum(len(p["train"]) for p in parts.values())
    # the pairs are EMD-smoothed: with `pairs_noise` they get the tracker noise model the daemon expects
    noise = {"i80pairs": NoiseModel() if cfg.pairs_noise else None}
    sources = [Source(p["train"], noise.get(k), (1 - cfg.sumo_share) * len(p["train"]) / n) for k, p in parts.items()]
    return sources, {f"val_{k}": p["val"] for k, p in parts.items()}


def with_noise_input(model):
    """The same network with the noise input (`DeepTrackConfig.noise_input`), its two decoder input
    columns zero: it predicts what `model` does until trained."""
    cfg = DeepTrackConfig(**{**model.config, "noise_input": True})
    new = build_deeptrack(cfg)
    sd = dict(model.state_dict())
    w = sd["dec.lstm.weight_ih_l0"]
    sd["dec.lstm.weight_ih_l0"] = torch.cat([w, torch.zeros(w.shape[0], 2, dtype=w.dtype)], 1)
    new.load_state_dict(sd)
    new.eval()
    return new


def draw_batch(sources: list[Source], batch: int, rng: np.random.Generator) -> dict:
    """One batch from one source, the source drawn by its share."""
    src = sources[rng.choice(len(sources), p=np.array([x.share for x in sources]) / sum(x.share for x in sources))]
    idx = np.sort(rng.choice(len(src.samples), batch, replace=False))
    noise = src.noise.draw(rng) if isinstance(src.noise, NoiseRange) else src.noise
    return to_batch(src.samples.take(idx), noise, rng)


def sumo_split(cfg: FinetuneConfig) -> tuple[Samples, Samples]:
    """The SUMO training cache and `max_sumo_val` samples of its validation cache (fixed draw)."""
    tr, va = Samples.load(Path(cfg.sumo) / "train.npz"), Samples.load(Path(cfg.sumo) / "val.npz")
    return tr, va.take(np.sort(np.random.default_rng(7).choice(len(va), cfg.max_sumo_val, replace=False)))


def finetune(cfg: FinetuneConfig) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    sources, val = real_split(cfg)
    if cfg.sumo_share > 0:
        sumo_tr, sumo_va = sumo_split(cfg)
        sources.append(Source(sumo_tr, NoiseRange(NoiseModel(), cfg.clean_share, cfg.noise_spread), cfg.sumo_share))
    model, ck = load_ckpt(cfg.base)
    if cfg.add_noise_input:
        model = with_noise_input(model)
    head = cfg.loss == "nll_head"
    if head:
        # the head learns the raw sigma; calibrate.py scales it afterwards (as on a fresh head)
        model.sigma_scale.fill_(1.0)
        model.sigma_floor.fill_(0.0)
        for p_ in model.parameters():
            p_.requires_grad_(False)
        model.dec.op.requires_grad_(True)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    key = "nll" if head else "rmse"

    def score() -> dict:
        rec = {f"{k}_{key}": evaluate_loss(model, v, None)[key] for k, v in val.items()}
        if cfg.sumo_share > 0:
            rec[f"sumo_val_{key}"] = evaluate_loss(model, sumo_va, NoiseModel())[key]
            if cfg.clean_share > 0:
                rec[f"sumo_val_clean_{key}"] = evaluate_loss(model, sumo_va, NoiseModel().scaled(0.0))[key]
        model.eval()
        return {**rec, "score": sum(rec.values())}

    hist = [{"step": 0, **score()}]
    best = hist[0]["score"]
    save_ckpt(out / "best.pt", model, _as_train_cfg(ck), {"finetune": asdict(cfg), "history": hist})
    sizes = {round(x.share, 3): len(x.samples) for x in sources}
    print(f"[finetune] training samples by batch share {sizes}; start {hist[0]}", flush=True)
    t0 = time.time()
    model.eval()  # BatchNorm statistics stay as trained on SUMO
    for step in range(1, cfg.steps + 1):
        b = draw_batch(sources, cfg.batch, rng)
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

    return TrainConfig(**{k: v for k, v in ck.get("train_config", {}).items() if k in TrainConfig.__dataclass_fields__})


def main(argv=None) -> None:
    from dataclasses import fields

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(FinetuneConfig):
        kind = type(f.default)
        conv = (lambda v: v.lower() in ("1", "true", "yes")) if kind is bool else kind
        p.add_argument("--" + f.name.replace("_", "-"), type=conv, default=f.default)
    r = finetune(FinetuneConfig(**vars(p.parse_args(argv))))
    best = min(r["history"], key=lambda h: h["score"])
    print(f"[finetune] best at step {best['step']}: {best} -> {r['checkpoint']}")


if __name__ == "__main__":
    main()
