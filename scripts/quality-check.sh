#!/usr/bin/env bash
# The figures of docs/quality.md: the release daemon on a loopback port; the real US-101 files replayed
# clean, with each tracker fault alone and with all of them; the unseen-layout SUMO holdout (if built,
# scripts/replay-check.sh makes it) clean and faulty; the daemon's live scores beside each replay; and the
# kinematic uncertainty measured on US-101 p1 (the first 900 s: the period whose tracks the model was
# fine-tuned and calibrated on, never p2) with the sigma tables that would give 95 % coverage.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
OUT=${OUT:-/tmp/quality}
mkdir -p "$OUT"
cargo build --release --locked --bin deeptrack
BIN=target/release/deeptrack
PORT=${PORT:-18081}
URL=http://127.0.0.1:$PORT
start() {
  $BIN serve --listen 127.0.0.1:$PORT > "$OUT/daemon-$1.log" 2>&1 &
  PID=$!
  for _ in $(seq 50); do curl -sf $URL/readyz >/dev/null && break; sleep 0.2; done
}
stop() { kill $PID 2>/dev/null || true; wait $PID 2>/dev/null || true; }
trap stop EXIT
US=../shared/data/ngsim-real/us101-0805-0835
ALL=drop=0.1,swap=0.01,jitter_ms=50,delay_ms=300
start us101
$BIN replay $US --url $URL --json "$OUT/us101_clean.json" > /dev/null
for f in drop=0.1 swap=0.01 jitter_ms=50 delay_ms=300 $ALL drop=0.1,burst=5; do
  $BIN replay $US --url $URL --faults "$f" --json "$OUT/us101_${f//[,=]/_}.json" > /dev/null
done
curl -s $URL/metrics | grep -E '^deeptrack_(plausibility_clamps|track_restitches|late_samples|coasted_predictions|fallback_switches)' > "$OUT/us101_counters.txt"
stop
start p1
$BIN replay $US --url $URL --duration-s 900 --json "$OUT/p1.json" > /dev/null
curl -s $URL/v1/quality > "$OUT/p1_quality.json"
stop
HOLDOUT=training/data/sumo/test/interchange_s201.csv
if [ -f "$HOLDOUT" ]; then
  start sumo
  $BIN replay "$HOLDOUT" --url $URL --from-s 300 --duration-s 300 --json "$OUT/sumo_clean.json" > /dev/null
  $BIN replay "$HOLDOUT" --url $URL --from-s 300 --duration-s 300 --faults "$ALL" --json "$OUT/sumo_faulty.json" > /dev/null
  stop
fi
python3 - "$OUT" <<'PYEOF'
import glob, json, math, os, sys
o = sys.argv[1]
f3 = lambda v: " / ".join(f"{x:.3f}" for x in v)
print("| run | coverage | RMSE 1/2/3/4/5 s (m) | inside 95 % | live RMSE (daemon) | live cv RMSE |")
print("|---|---|---|---|---|---|")
for p in sorted(glob.glob(f"{o}/us101_*.json")) + sorted(glob.glob(f"{o}/sumo_*.json")):
    r = json.load(open(p)); l = r.get("live") or {}
    name = os.path.basename(p)[:-5]
    print(f"| {name} | {r['coverage']:.3f} | {f3(r['rmse_m'])} | {f3(r['inside_95'])} | {f3(l.get('rmse_m', []))} (n {l.get('n_scored')}) | {f3(l.get('cv_rmse_m', []))} |")
    print(f"|  | served by {r['served_by']}, coasted {r['n_coasted']}, backwards points {r['n_backwards_points']}, replay n {r['n_scored']} | | | | |")
print("\ncounters after the US-101 runs (clean and faulty together):")
print(open(f"{o}/us101_counters.txt").read())
q = json.load(open(f"{o}/p1_quality.json"))["total"]
chi = 5.991464547107979
print("\nkinematic uncertainty on US-101 p1 (first 900 s):")
for m in ("cv", "decay"):
    a = q[m]
    print(f"  {m}: n {a['n']}, RMSE lon {f3(a['rmse_lon_m'])}, lat {f3(a['rmse_lat_m'])}, inside 95 % {f3(a['inside_95'])}")
    # scale per horizon that would move the 95 % ellipse's coverage to 0.95 for a Gaussian error
    s = [math.sqrt(-chi / (2 * math.log(max(1e-9, 1 - min(c, 0.999999))))) for c in a["inside_95"]]
    print(f"    sigma scale for 95 %: {f3(s)}")
PYEOF
