#!/usr/bin/env bash
# Creates training/.venv and installs the training side (torch, SUMO, onnx, ...).
# Idempotent: re-running only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x training/.venv/bin/python ]; then
  "$PY" -m venv training/.venv
fi
training/.venv/bin/python -m pip install -q --upgrade pip
training/.venv/bin/python -m pip install -q -e training
echo "venv ready: training/.venv ($(training/.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))"
