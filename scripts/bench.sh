#!/usr/bin/env bash
# One table: tract (dense and split graphs) vs onnxruntime vs torch per batch size on the same ONNX
# and inputs, and the daemon's full tick for 50/200/500 vehicles; all pinned to one core.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --example bench_infer
CORE=${CORE:-1}
taskset -c "$CORE" target/release/examples/bench_infer --inputs /tmp/bench_inputs.bin > /tmp/tract.jsonl
taskset -c "$CORE" training/.venv/bin/python -m deeptrack_train.bench --inputs /tmp/bench_inputs.bin --tract /tmp/tract.jsonl
