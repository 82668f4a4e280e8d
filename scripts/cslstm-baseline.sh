#!/usr/bin/env bash
# Issue 22, part 5: the paper's main baseline, the CS-LSTM re-implementation (`model.py`,
# `--model cslstm`: one shared LSTM encoder, the 13x3 social grid, no manoeuvre classes, the plain
# form without the kinematic prior, as in Deo & Trivedi 2018), trained on the same SUMO training
# scenes as DeepTrack (7 MSE epochs of 250,000 samples, lr 1e-3 x 0.8 an epoch, the tracker noise
# model; no NLL phase and no real fine-tuning), then evaluated beside the shipped DeepTrack (its split
# graphs back to a checkpoint, recover.py) on the same samples as models/metrics.md. Builds the SUMO
# sample cache when missing (11 min here); training 10.5 min, evaluation 1.5 min on 2 cores.
# Writes models/cslstm.{json,md}.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
PY=training/.venv/bin/python
R=training/runs
bash scripts/sumo-cache.sh
mkdir -p $R
[ -f $R/recovered.pt ] || $PY -m deeptrack_train.recover models/deeptrack.onnx $R/recovered.pt
$PY -m deeptrack_train.train --model cslstm --data training/data/cache --threads 2 --epochs-mse 7 \
  --epochs-nll 0 --epoch-samples 250000 --lr 1e-3 --lr-decay 0.8 --patience 3 --budget-min 30 \
  --out $R/cslstm
OUT=$(mktemp -d)
$PY -m deeptrack_train.evaluate --deeptrack $R/recovered.pt --extra cslstm=$R/cslstm/best.pt \
  --data training/data/cache --out "$OUT" --max-sumo 100000
cp "$OUT/metrics.json" models/cslstm.json
cp "$OUT/metrics.md" models/cslstm.md
