#!/usr/bin/env bash
# The tables of docs/benchmarks.md, everything pinned to one core (CORE, default 1):
#  1. each shipped graph alone, tract (and the daemon's engine: Rust for the split graphs) vs
#     onnxruntime per batch size on the same inputs;
#  2. model inference per vehicle (dense graph, split graphs as the daemon runs them), tract vs
#     onnxruntime vs torch on the same inputs (a synthetic 500-vehicle jam);
#  3. the daemon's full tick (resample + grid + inference + JSON) for 50/200/500 vehicles;
# each per-vehicle figure also as a multiple of the floor bench_infer measures first, in the same run
# (the graphs' multiply-adds per vehicle over this core's best single-thread product rate).
# With REFERENCE=1 (needs the checkpoint) the model is also exported as trained, without the serving
# rewrites of training/deeptrack_train/fast.py, and its graphs are timed beside the shipped ones.
# RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR=target/native scripts/bench.sh: the opt-in build.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
bash scripts/setup-python.sh
CORE=${CORE:-1}
PY=training/.venv/bin/python
CKPT=${CKPT:-training/runs/dt_own/best.pt}
TARGET=${CARGO_TARGET_DIR:-target}
cargo build --release --locked --example bench_infer --example time_graph
OUT=$(mktemp -d)
# BESIDE=OTHER/deeptrack.onnx: also the split tick of another build's graphs, alternately with these
taskset -c "$CORE" "$TARGET/release/examples/bench_infer" --inputs "$OUT/inputs.bin" ${BESIDE:+--beside "$BESIDE"} > "$OUT/tract.jsonl"
GRAPHS="models/deeptrack.ego_encoder.onnx models/deeptrack.nbr_encoder.onnx models/deeptrack.head.onnx models/deeptrack.onnx"
if [ "${REFERENCE:-0}" = 1 ]; then
  $PY -m deeptrack_train.export --ckpt "$CKPT" --form reference --out "$OUT/reference/deeptrack.onnx" > /dev/null
  GRAPHS="$GRAPHS $OUT/reference/deeptrack.ego_encoder.onnx $OUT/reference/deeptrack.nbr_encoder.onnx $OUT/reference/deeptrack.head.onnx"
fi
for g in $GRAPHS; do
  # the shipped graphs also as the daemon serves them (in Rust), alternately with tract
  case "$g" in models/deeptrack*.onnx) ENGINE="--engine daemon" ;; *) ENGINE="" ;; esac
  taskset -c "$CORE" "$TARGET/release/examples/time_graph" "$g" 1,64,256 --json $ENGINE >> "$OUT/tract.jsonl"
done
taskset -c "$CORE" $PY -m deeptrack_train.bench --inputs "$OUT/inputs.bin" --tract "$OUT/tract.jsonl" --ckpt "$CKPT"
