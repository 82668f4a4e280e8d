"""Accuracy of model variants side by side, against the first one (the faithful model):

    python -m deeptrack_train.compare --out models/variants \\
        faithful=training/runs/deeptrack/shipped.pt own=training/runs/deeptrack_own_h2/best.pt

Same test split, same noise draw, same real-data samples for every checkpoint; writes <out>.json and
<out>.md (RMSE at 1-5 s, NLL, and each horizon's change against the first checkpoint in %).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .evaluate import SHARED, datasets, evaluate_dataset


def compare(ckpts: dict[str, str], data: Path, shared: Path | None, max_sumo: int = 0) -> dict:
    """Every checkpoint on every dataset of `evaluate.datasets` (same samples, same noise draw)."""
    from .train import load_ckpt

    models = {name: load_ckpt(p)[0] for name, p in ckpts.items()}
    out = {"checkpoints": ckpts, "datasets": {}}
    for ds, (s, nz) in datasets(data, shared, max_sumo).items():
        r = evaluate_dataset(s, models, nz, regime_table=False)
        base = r["models"][next(iter(ckpts))]["rmse_m"]
        for name in ckpts:
            m = r["models"][name]
            m["rmse_change_pct"] = [100.0 * (x / b - 1.0) for x, b in zip(m["rmse_m"], base, strict=True)]
        out["datasets"][ds] = r
    return out


def markdown(res: dict) -> str:
    lines = ["| dataset | model | n | RMSE 1 s | 2 s | 3 s | 4 s | 5 s | change vs first (1–5 s) | NLL |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for ds, d in res["datasets"].items():
        for name, m in d["models"].items():
            ch = " / ".join(f"{x:+.1f} %" for x in m["rmse_change_pct"]) if "rmse_change_pct" in m else "–"
            nll = f"{m['nll']:.2f}" if m.get("nll") is not None else "–"
            lines.append(f"| {ds} | {name} | {d['n_samples']} | " + " | ".join(f"{x:.3f}" for x in m["rmse_m"])
                         + f" | {ch} | {nll} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", nargs="+", help="name=path; the first is the reference")
    p.add_argument("--data", type=Path, default=Path("training/data/cache"))
    p.add_argument("--shared", type=Path, default=SHARED)
    p.add_argument("--max-sumo", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("models/variants"))
    a = p.parse_args(argv)
    ckpts = dict(c.split("=", 1) for c in a.ckpt)
    res = compare(ckpts, a.data, a.shared, a.max_sumo)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    md = markdown(res)
    a.out.with_suffix(".md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
