#!/usr/bin/env bash
# Rebuilds everything offline from scratch: SUMO scenes -> sample cache -> DeepTrack and CS-LSTM
# (trained side by side, one core each) -> ONNX export + test vectors -> metrics, plots -> parity
# fixture. About an hour on 2 cores. Outputs: models/, tests/fixtures/; intermediates: training/data,
# training/runs (ignored by git).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
PY=training/.venv/bin/python
RUNS=${RUNS:-6}
DURATION=${DURATION:-1500}
EPOCHS_MSE=${EPOCHS_MSE:-4}
EPOCHS_NLL=${EPOCHS_NLL:-3}
start=$(date +%s)
$PY -m deeptrack_train.sumo_scenes --runs "$RUNS" --duration-s "$DURATION" --out training/data/sumo
$PY -m deeptrack_train.data --scenes training/data/sumo --out training/data/cache
mkdir -p training/runs
for m in deeptrack cslstm; do
  $PY -m deeptrack_train.train --model $m --out training/runs/$m --epochs-mse "$EPOCHS_MSE" \
    --epochs-nll "$EPOCHS_NLL" --budget-min 50 > training/runs/$m.log 2>&1 &
done
wait
grep -h '^\[train\]' training/runs/deeptrack.log training/runs/cslstm.log
# the faithful (ego-frame) model and the scene-level one (own frame) from the same start, with the
# same extra MSE epochs, then the sigma/rho head (models/README.md, "Training"); one core each
T="$PY -m deeptrack_train.train --threads 1"
HEAD="--epochs-mse 0 --epochs-nll 3 --lr 2e-3 --lr-decay 0.7 --nll-head-only true --max-train 300000 --seed 3"
R=training/runs
for f in ego own; do
  ( $T --init $R/deeptrack/best.pt --nbr-frame $f --epochs-mse 2 --epochs-nll 0 --lr 5e-4 --lr-decay 0.6 --out $R/dt_$f.1
    $T --init $R/dt_$f.1/best.pt --epochs-mse 2 --epochs-nll 0 --lr 3e-4 --lr-decay 0.6 --seed 2 --out $R/dt_$f.2
    $T --init $R/dt_$f.2/best.pt $HEAD --out $R/dt_$f ) > $R/dt_$f.log 2>&1 &
done
wait
$PY -m deeptrack_train.export --ckpt $R/dt_own/best.pt --out models/deeptrack.onnx --version deeptrack-sumo-0.2.0
$PY -m deeptrack_train.export --ckpt $R/dt_ego/best.pt --out models/faithful/deeptrack.onnx --version deeptrack-sumo-0.2.0-faithful
$PY -m deeptrack_train.evaluate --deeptrack $R/dt_own/best.pt --cslstm $R/cslstm/best.pt
$PY -m deeptrack_train.compare --out models/variants faithful=$R/dt_ego/best.pt scene_level=$R/dt_own/best.pt
$PY -m deeptrack_train.fixture --onnx models/deeptrack.onnx --out tests/fixtures
echo "rebuilt in $(( ($(date +%s) - start) / 60 )) min"
