#!/usr/bin/env bash
# The larger replay runs of the model card: starts the release daemon on a loopback port, replays the
# real US-101 files and a 300 s window of an unseen-layout SUMO test scene (the interchange family,
# EIDM/CACC drivers: never used in training) at --speed max, twice for the SUMO window, and evaluates
# the same window offline in Python. The daemon serves the network alone (mixture and fallback off:
# what the offline evaluation scores; with the mixture on, the served predictions are a blend learned
# live, and the second SUMO run would start from what the first one learned).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
bash scripts/setup-python.sh
OUT=${OUT:-/tmp/replay}
mkdir -p "$OUT"
PY=training/.venv/bin/python
HOLDOUT=training/data/sumo/test/interchange_s201.csv
[ -f "$HOLDOUT" ] || $PY -m deeptrack_train.sumo_scenes --plan test --out training/data/sumo/test --jobs 2
cargo build --release --locked --bin deeptrack
BIN=target/release/deeptrack
DEEPTRACK_MIXTURE_ENABLED=false DEEPTRACK_FALLBACK_ENABLED=false $BIN serve --listen 127.0.0.1:18080 > "$OUT/daemon.log" 2>&1 &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 50); do curl -sf 127.0.0.1:18080/readyz >/dev/null && break; sleep 0.2; done
URL=http://127.0.0.1:18080
$BIN replay "$HOLDOUT" --url $URL --speed max --from-s 300 --duration-s 300 --json "$OUT/sumo_a.json"
$BIN replay "$HOLDOUT" --url $URL --speed max --from-s 300 --duration-s 300 --json "$OUT/sumo_b.json"
$PY -m deeptrack_train.offline_scene "$HOLDOUT" --from-s 300 --duration-s 300 --json "$OUT/sumo_offline.json" > /dev/null
$BIN replay ../shared/data/ngsim-real/us101-0805-0835 --url $URL --speed max --json "$OUT/us101.json"
$PY - "$OUT" <<'PYEOF'
import json, sys
o = sys.argv[1]
a, b, off = (json.load(open(f"{o}/{n}.json")) for n in ("sumo_a", "sumo_b", "sumo_offline"))
timing = {"updates_per_s", "latency_ms", "wall_s"}
same = {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}
print("two runs identical apart from timing:", same)
print("replay  n", a["n_scored"], "rmse", a["rmse_m"])
print("offline n", off["n_samples"], "rmse", [round(x, 6) for x in off["deeptrack"]["rmse_m"]])
print("relative diff %:", [round(100 * (x - y) / y, 4) for x, y in zip(a["rmse_m"], off["deeptrack"]["rmse_m"])])
print("offline CV rmse", [round(x, 3) for x in off["cv"]["rmse_m"]])
print("inside 95 % ellipse: replay", a["inside_95"], "offline", [round(x, 4) for x in off["deeptrack"]["inside_95"]])
us = json.load(open(f"{o}/us101.json"))
print("us101 replay n", us["n_scored"], "rmse", us["rmse_m"], "inside 95 %", us["inside_95"])
PYEOF
