"""Training on CPU: MSE first, then Gaussian NLL (as CS-LSTM), early stopping on validation.

    python -m deeptrack_train.train --model deeptrack --data training/data/cache --out training/runs/dt
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .data import NoiseModel, Samples, to_batch
from .interface import IFACE
from .model import build, mse_loss, n_params, nll_loss


@dataclass
class TrainConfig:
    model: str = "deeptrack"  # deeptrack | cslstm | a variant name (DT0*, DT1, ..)
    data: str = "training/data/cache"
    out: str = "training/runs/deeptrack"
    epochs_mse: int = 4
    epochs_nll: int = 4
    batch: int = 128
    lr: float = 1e-3
    lr_decay: float = 0.7  # multiplies the learning rate after every epoch (per phase)
    max_train: int = 0  # 0 = all training samples
    max_val: int = 20_000
    patience: int = 2
    budget_min: float = 55.0  # wall-clock budget; training stops after the epoch that crosses it
    seed: int = 0
    threads: int = 1
    noise: str = "tracker"  # tracker (data.NoiseModel) | white (round 1's jitter only) | none
    epoch_samples: int = 0  # >0: each epoch draws this many training samples afresh (0 = all, once each)
    residual: bool = True  # kinematic prior + velocity inputs (model.DeepTrackConfig), for a fresh model
    init: str = ""  # checkpoint to start from (fine-tuning)
    # neighbour frame (ego | own) of a fresh model (default own); with init: switch the checkpoint's
    # frame, keeping the weights
    nbr_frame: str = ""
    nll_head_only: bool = False  # NLL phase trains only the output layer's sigma/rho rows (means frozen)
    bn_recal_batches: int = 100  # batches of 512 used to re-estimate BatchNorm statistics (see recalibrate_bn)


def make_noise(kind: str) -> NoiseModel | None:
    """The named noise model of `TrainConfig.noise`."""
    if kind == "tracker":
        return NoiseModel()
    if kind == "white":
        return NoiseModel.white()
    if kind == "none":
        return None
    raise ValueError(f"unknown noise model {kind!r}")


def recalibrate_bn(model, s: Samples, noise: NoiseModel, n_batches: int = 100, batch: int = 512,
                   seed: int = 99) -> None:  # fmt: skip
    """Re-estimates BatchNorm population statistics from training batches (cumulative average).

    With Adam moving the weights quickly, the default exponential running statistics lag behind and
    make eval-mode outputs noisy (measured here: val RMSE jumping 2.6 -> 3.5 m between epochs while
    batch-statistics RMSE stayed at 2.6-2.8 m). A pass without gradients fixes the estimate.
    """
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    if not bns:
        return
    rng = np.random.default_rng(seed)
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    model.train()
    with torch.no_grad():
        for _ in range(n_batches):
            b = to_batch(s.take(np.sort(rng.choice(len(s), min(batch, len(s)), replace=False))), noise, rng)
            model.forward_sparse(b["ego"], b["nbr"], b["nbr_index"])
    for m, mom in zip(bns, saved, strict=True):
        m.momentum = mom
    model.eval()


def evaluate_loss(model, s: Samples, noise: NoiseModel, batch: int = 512, seed: int = 1234) -> dict:
    """Validation RMSE (all steps) and NLL with a fixed noise draw."""
    rng = np.random.default_rng(seed)
    model.eval()
    se, nll, n = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(s), batch):
            b = to_batch(s.take(np.arange(i, min(i + batch, len(s)))), noise, rng)
            p = model.forward_sparse(b["ego"], b["nbr"], b["nbr_index"])
            k = len(b["ego"])
            se += mse_loss(p, b["fut"]).item() * k
            nll += nll_loss(p, b["fut"]).item() * k
            n += k
    model.train()
    return {"rmse": (se / n) ** 0.5, "nll": nll / n}


def save_ckpt(path: Path, model, cfg: TrainConfig, extra: dict) -> None:
    torch.save({"state_dict": model.state_dict(), "model_config": model.config, "kind": cfg.model,
                "train_config": asdict(cfg), **extra}, path)  # fmt: skip


def load_ckpt(path: str | Path):
    ck = torch.load(path, map_location="cpu", weights_only=False)
    kind = ck["kind"]
    mc = {k: v for k, v in ck["model_config"].items() if k != "extra"}
    m = build("cslstm" if kind == "cslstm" else "deeptrack", **mc)
    sd = dict(ck["state_dict"])
    sd.setdefault("sigma_floor", torch.zeros(IFACE.fut_len))  # checkpoints from before the floor
    m.load_state_dict(sd)
    m.eval()
    return m, ck


def train(cfg: TrainConfig) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(cfg.data)
    tr = Samples.load(data / "train.npz")
    va = Samples.load(data / "val.npz")
    if cfg.max_train and len(tr) > cfg.max_train:
        tr = tr.take(np.sort(rng.choice(len(tr), cfg.max_train, replace=False)))
    if cfg.max_val and len(va) > cfg.max_val:
        va = va.take(np.sort(np.random.default_rng(7).choice(len(va), cfg.max_val, replace=False)))
    noise = make_noise(cfg.noise)
    if cfg.init:
        model, ck = load_ckpt(cfg.init)
        if cfg.nbr_frame and cfg.nbr_frame != model.config.get("nbr_frame", "ego"):
            mc = {**ck["model_config"], "nbr_frame": cfg.nbr_frame}
            warm = build("deeptrack", **{k: v for k, v in mc.items() if k != "extra"})
            missing, unexpected = warm.load_state_dict(model.state_dict(), strict=False)
            stray = [k for k in missing + unexpected if not k.startswith("nbr_offset.")]
            assert not stray, (missing, unexpected)
            model = warm
        model.train()
    elif cfg.model == "cslstm":
        model = build(cfg.model)
    else:
        model = build(cfg.model, nbr_frame=cfg.nbr_frame or "own", kinematic_prior=cfg.residual,
                      velocity_inputs=cfg.residual)  # fmt: skip
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    print(f"[train] {cfg.model}: {n_params(model)} params, {len(tr)} train / {len(va)} val samples", flush=True)
    hist = []
    t_start = time.time()
    best = {"phase": None, "score": float("inf")}
    model.train()
    for phase in ("mse", "nll"):
        n_ep = cfg.epochs_mse if phase == "mse" else cfg.epochs_nll
        if n_ep == 0:
            continue
        best_score, bad = float("inf"), 0
        lr0 = cfg.lr if phase == "mse" else cfg.lr * 0.5
        head_only = phase == "nll" and cfg.nll_head_only
        if head_only:
            # uncertainty without touching the means: only the output layer learns, and only through
            # sigma and rho (mu is detached in the loss); BatchNorm statistics stay as they are
            for p_ in model.parameters():
                p_.requires_grad_(False)
            for p_ in model.dec.op.parameters():
                p_.requires_grad_(True)
            opt = torch.optim.Adam(model.dec.op.parameters(), lr=lr0)
        for ep in range(n_ep):
            for g in opt.param_groups:
                g["lr"] = lr0 * cfg.lr_decay**ep
            perm = rng.permutation(len(tr))
            if cfg.epoch_samples:
                perm = perm[:cfg.epoch_samples]
            nb = len(perm) // cfg.batch
            bar = tqdm(range(nb), desc=f"{cfg.model} {phase} ep{ep}", mininterval=10, ncols=100)
            run = 0.0
            if head_only:
                model.eval()
            for j in bar:
                b = to_batch(tr.take(np.sort(perm[j * cfg.batch:(j + 1) * cfg.batch])), noise, rng)
                p = model.forward_sparse(b["ego"], b["nbr"], b["nbr_index"])
                if head_only:
                    p = torch.cat([p[..., :2].detach(), p[..., 2:]], -1)
                loss = mse_loss(p, b["fut"]) if phase == "mse" else nll_loss(p, b["fut"])
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                opt.step()
                run = 0.98 * run + 0.02 * loss.item() if j else loss.item()
                if j % 50 == 0:
                    bar.set_postfix(loss=f"{run:.3f}")
            if not head_only:
                recalibrate_bn(model, tr, noise, cfg.bn_recal_batches)
            v = evaluate_loss(model, va, noise)
            elapsed = (time.time() - t_start) / 60
            rec = {"phase": phase, "epoch": ep, "train_loss": run, **{f"val_{k}": x for k, x in v.items()},
                   "minutes": elapsed}  # fmt: skip
            hist.append(rec)
            print(f"[train] {json.dumps(rec)}", flush=True)
            score = v["rmse"] if phase == "mse" else v["nll"]
            if score < best_score - 1e-4:
                best_score, bad = score, 0
                save_ckpt(out / f"best_{phase}.pt", model, cfg, {"val": v, "epoch": ep})
            else:
                bad += 1
            if bad >= cfg.patience or elapsed > cfg.budget_min:
                break
        # continue the next phase from this phase's best weights
        model.load_state_dict(torch.load(out / f"best_{phase}.pt", weights_only=False)["state_dict"])
        model.train()
        best = {"phase": phase, "score": best_score}
        if (time.time() - t_start) / 60 > cfg.budget_min and phase == "mse" and cfg.epochs_nll:
            # out of time: still give the uncertainty head one short NLL epoch
            cfg.epochs_nll = 1
    final = out / f"best_{best['phase']}.pt"
    model.load_state_dict(torch.load(final, weights_only=False)["state_dict"])
    if not cfg.nll_head_only:
        recalibrate_bn(model, tr, noise, 2 * cfg.bn_recal_batches)
    save_ckpt(out / "best.pt", model, cfg, {"history": hist})
    (out / "history.json").write_text(json.dumps(hist, indent=1))
    return {"checkpoint": str(out / "best.pt"), "history": hist, "minutes": (time.time() - t_start) / 60}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    for f in fields(TrainConfig):
        kind = type(f.default)
        conv = (lambda v: v.lower() in ("1", "true", "yes")) if kind is bool else kind
        p.add_argument("--" + f.name.replace("_", "-"), type=conv, default=f.default)
    a = p.parse_args(argv)
    r = train(TrainConfig(**vars(a)))
    print(f"[train] done in {r['minutes']:.1f} min -> {r['checkpoint']}")


if __name__ == "__main__":
    main()
