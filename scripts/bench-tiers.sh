#!/usr/bin/env bash
# tract's x86-64 kernel tiers on this machine, alternating (ROUNDS, default 2), one core (CORE, 1):
#   default  every kernel this CPU has (AVX-512 here);
#   avx2     as a CPU with AVX2 and FMA but no AVX-512 (most small x86 roadside boxes);
#   sse2     as the x86-64 baseline without AVX, which the default build already targets.
# The build is the same: tract chooses its product and activation kernels at run time, and
# TRACT_CPU_ISA takes features out of what it detected. Prints, per run, the floor's product rates,
# tract's per-vehicle split inference at batch 64 and the 50/200/500-vehicle ticks (bench_infer).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
CORE=${CORE:-1}
ROUNDS=${ROUNDS:-2}
TARGET=${CARGO_TARGET_DIR:-target}
cargo build --release --locked --example bench_infer
NO_AVX512="-avx512f,-avx512vnni,-avx512fp16"
BASELINE="$NO_AVX512,-avxvnni,-fma,-avx2,-f16c,-avx"
OUT=$(mktemp -d)
for round in $(seq "$ROUNDS"); do
  for tier in default avx2 sse2; do
    case $tier in default) isa="" ;; avx2) isa="$NO_AVX512" ;; sse2) isa="$BASELINE" ;; esac
    TRACT_CPU_ISA="$isa" taskset -c "$CORE" "$TARGET/release/examples/bench_infer" --batches 64 \
      --seconds 1 --inputs "$OUT/inputs.bin" > "$OUT/run.jsonl"
    python3 - "$round" "$tier" "$OUT/run.jsonl" <<'PY'
import json, sys
rnd, tier, path = sys.argv[1:4]
rows = [json.loads(x) for x in open(path) if x.strip()]
fl = next(r for r in rows if r["kind"] == "floor")
rate = {(p["engine"], p["m"]): p["gmacs"] for p in fl["products"]}
split = next(r for r in rows if r["kind"] == "infer" and r["engine"] == "tract_split")
ticks = {r["vehicles"]: r for r in rows if r["kind"] == "tick" and r["graph"] == "split"}
print(f"| {rnd} | {tier} | {rate[('tract', 64)]:.1f} / {rate[('tract', 512)]:.1f} G/s | "
      f"{split['us_per_vehicle']:.0f} µs ({split['x_floor']:.1f}x) | "
      + " | ".join(f"{ticks[n]['tick_ms']:.1f} ms ({ticks[n]['tick_x_floor']:.1f}x)" for n in (50, 200, 500)) + " |")
PY
  done
done
