#!/usr/bin/env bash
# Rebuilds the shipped model offline from scratch (models/README.md, "How it was made"):
#   SUMO scenario plans (train / val / test, sumo_scenes.PLANS) -> sample cache (scenario split)
#   -> DeepTrack, residual over constant velocity, scene-level frame (MSE) -> sigma/rho head (NLL)
#   -> fine-tuning mixed with the real US-101 08:05-08:20 fragments -> per-horizon sigma calibration
#   -> the faithful (ego-frame) form from the same weights -> ONNX export + test vectors -> metrics,
#   realism plots, variants -> parity fixture.
# About 2 h on 2 cores (113 min measured, docs/rebuild.md). Outputs: models/, tests/fixtures/parity.json;
# intermediates: training/data, training/runs (ignored by git).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
PY=training/.venv/bin/python
EPOCHS=${EPOCHS:-7}
VERSION=${VERSION:-deeptrack-sumo-0.3.0}
R=training/runs
start=$(date +%s)
for plan in test val train; do
  $PY -m deeptrack_train.sumo_scenes --plan $plan --out training/data/sumo/$plan --jobs 2
done
$PY -m deeptrack_train.data --plans training/data/sumo --out training/data/cache --jobs 2
mkdir -p $R
T="$PY -m deeptrack_train.train --data training/data/cache --threads 2"
FT="$PY -m deeptrack_train.finetune --threads 2 --sumo-share 0.5"
HEAD="--epochs-mse 0 --epochs-nll 2 --lr 2e-3 --lr-decay 0.7 --nll-head-only true --epoch-samples 120000 --max-val 20000"
$T --out $R/dt --epochs-mse "$EPOCHS" --epochs-nll 0 --epoch-samples 250000 --lr 1e-3 --lr-decay 0.8 \
  --patience 3 --max-val 30000 --budget-min 80
$T --init $R/dt/best.pt --out $R/dt_head $HEAD
$FT --base $R/dt_head/best.pt --out $R/ft --steps 1500 --eval-every 100 --lr 1e-4
$FT --base $R/ft/best.pt --out $R/ft_head --steps 11000 --eval-every 1000 --lr 5e-4 --loss nll_head
$PY -m deeptrack_train.calibrate $R/ft_head/best.pt $R/final.pt
# the paper's neighbour frame from the same weights: one MSE epoch, then the same steps
$T --init $R/dt/best.pt --nbr-frame ego --out $R/ego --epochs-mse 1 --epochs-nll 0 --epoch-samples 200000 \
  --lr 3e-4 --lr-decay 0.7 --max-val 30000
$T --init $R/ego/best.pt --out $R/ego_head $HEAD
$FT --base $R/ego_head/best.pt --out $R/ego_ft --steps 1500 --eval-every 100 --lr 1e-4
$FT --base $R/ego_ft/best.pt --out $R/ego_ft_head --steps 3000 --eval-every 500 --lr 1e-3 --loss nll_head
$PY -m deeptrack_train.calibrate $R/ego_ft_head/best.pt $R/final_ego.pt
$PY -m deeptrack_train.export --ckpt $R/final.pt --out models/deeptrack.onnx --version "$VERSION"
$PY -m deeptrack_train.export --ckpt $R/final_ego.pt --out models/faithful/deeptrack.onnx --version "$VERSION-faithful"
$PY -m deeptrack_train.evaluate --deeptrack $R/final.pt --extra sumo_only=$R/dt_head/best.pt \
  faithful=$R/final_ego.pt --out models --max-sumo 100000
$PY -m deeptrack_train.realism --scenes training/data/sumo/train --out models
$PY -m deeptrack_train.fixture --onnx models/deeptrack.onnx --out tests/fixtures
echo "rebuilt in $(( ($(date +%s) - start) / 60 )) min"
