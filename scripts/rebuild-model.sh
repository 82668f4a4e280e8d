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
$PY -m deeptrack_train.export --ckpt training/runs/deeptrack/best.pt --out models/deeptrack.onnx
$PY -m deeptrack_train.evaluate --deeptrack training/runs/deeptrack/best.pt --cslstm training/runs/cslstm/best.pt
$PY -m deeptrack_train.fixture --onnx models/deeptrack.onnx --out tests/fixtures
echo "rebuilt in $(( ($(date +%s) - start) / 60 )) min"
