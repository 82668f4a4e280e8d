#!/usr/bin/env bash
# The served mixture against each expert and the round-2 fallback, on the same samples (the figures
# of docs/quality.md, "The served mixture"). The release daemon on a loopback port, with the shipped
# config (mixture on) and with the mixture off (the fallback serves):
# - real US-101 (the shared files): the first 900 s from a fresh mixture, then the last 900 s on
#   what it learned (the held-out period);
# - the unseen-layout SUMO scene (interchange family, EIDM/CACC drivers; built if missing), 300 s
#   fresh then the next 300 s warm;
# - the SUMO window again in 30 s pieces from a fresh mixture: the warm-up curve;
# - one daemon that replays the SUMO window and then the US-101 second half, against the second
#   half after its own first half (does a change of road cost the second recording anything?);
# - the SUMO windows again with tracker noise (`--faults $NOISE`: a drifting track error and white
#   noise on every position; the live scores compare with the noisy positions the daemon sees).
# Each line: RMSE at 1/2/3/4/5 s of what was served and, from the daemon's live scores of the same
# predictions, of each expert; the served share inside the 95 % ellipse.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
bash scripts/setup-python.sh
OUT=${OUT:-/tmp/mixture}
mkdir -p "$OUT"
PY=training/.venv/bin/python
HOLDOUT=training/data/sumo/test/interchange_s201.csv
[ -f "$HOLDOUT" ] || $PY -m deeptrack_train.sumo_scenes --plan test --runs-per-family 1 --out training/data/sumo/test
cargo build --release --locked --bin deeptrack
BIN=target/release/deeptrack
PORT=${PORT:-18082}
URL=http://127.0.0.1:$PORT
US=../shared/data/ngsim-real/us101-0805-0835
start() {
  env "${@:2}" $BIN serve --listen 127.0.0.1:$PORT > "$OUT/daemon-$1.log" 2>&1 &
  PID=$!
  for _ in $(seq 50); do curl -sf $URL/readyz >/dev/null && break; sleep 0.2; done
}
stop() { kill $PID 2>/dev/null || true; wait $PID 2>/dev/null || true; }
trap stop EXIT
run() { $BIN replay "$2" --url $URL "${@:3}" --json "$OUT/$1.json" > /dev/null; }
for mode in mixture fallback; do
  env=(); [ $mode = fallback ] && env=(DEEPTRACK_MIXTURE_ENABLED=false)
  start us101-$mode "${env[@]}"
  run us101_p1_$mode $US --fresh --duration-s 900
  run us101_p2_$mode $US --from-s 900
  curl -s $URL/v1/quality > "$OUT/us101_quality_$mode.json"
  stop
  start sumo-$mode "${env[@]}"
  run sumo_a_$mode "$HOLDOUT" --fresh --from-s 300 --duration-s 300
  run sumo_b_$mode "$HOLDOUT" --from-s 600 --duration-s 300
  stop
done
start warmup
for k in $(seq 0 9); do
  fresh=(); [ $k = 0 ] && fresh=(--fresh)
  run warmup_$k "$HOLDOUT" "${fresh[@]}" --from-s $((300 + 30 * k)) --duration-s 30
done
stop
start sequence
run seq_sumo "$HOLDOUT" --fresh --from-s 300 --duration-s 300
curl -s $URL/v1/quality > "$OUT/seq_sumo_quality.json"
run seq_us101_p2 $US --from-s 900
stop
NOISE=${NOISE:-drift_m=0.2,noise_m=0.05}
start noisy
run sumo_noisy_a "$HOLDOUT" --fresh --from-s 300 --duration-s 300 --faults "$NOISE"
run sumo_noisy_b "$HOLDOUT" --from-s 600 --duration-s 300 --faults "$NOISE"
stop
$PY - "$OUT" <<'PYEOF'
import json, sys
o = sys.argv[1]
f = lambda v: " / ".join(f"{x:.3f}" for x in v)
def line(name):
    r = json.load(open(f"{o}/{name}.json")); l = r["live"]
    served = l["rmse_m"]; cv = l["cv_rmse_m"]
    best = [min(x) for x in zip(l["network_rmse_m"], cv, l["decay_rmse_m"], l["idm_rmse_m"])]
    print(f"| {name} | {l['n_scored']} | {f(served)} | {f(l['network_rmse_m'])} | {f(cv)} | {f(l['decay_rmse_m'])} | {f(l['idm_rmse_m'])} "
          f"| {f([100 * (s / b - 1) for s, b in zip(served, best)])} | {f([100 * (s / c - 1) for s, c in zip(served, cv)])} "
          f"| {f(l['inside_95'])} |")
print("| run | n | served RMSE 1-5 s (m) | network | cv | decay | idm | served vs best expert (%) | served vs cv (%) | served inside 95 % |")
print("|---|---|---|---|---|---|---|---|---|---|")
for mode in ("mixture", "fallback"):
    for run in ("us101_p1", "us101_p2", "sumo_a", "sumo_b"):
        line(f"{run}_{mode}")
line("seq_sumo"); line("seq_us101_p2"); line("sumo_noisy_a"); line("sumo_noisy_b")
print("\nwarm-up on the SUMO scene, 30 s windows from a fresh mixture: served vs the best expert (%)")
for k in range(10):
    l = json.load(open(f"{o}/warmup_{k}.json"))["live"]
    best = [min(x) for x in zip(l["network_rmse_m"], l["cv_rmse_m"], l["decay_rmse_m"], l["idm_rmse_m"])]
    print(f"  {30 * k:>3}-{30 * k + 30} s: {f([100 * (s / b - 1) for s, b in zip(l['rmse_m'], best)])}, inside 95 % {f(l['inside_95'])}")
a, b = (json.load(open(f"{o}/{n}.json"))["live"]["rmse_m"] for n in ("us101_p2_mixture", "seq_us101_p2"))
print("US-101 second half after the SUMO window vs after its own first half (%):", f([100 * (y / x - 1) for x, y in zip(a, b)]))
print("sigma scale after the SUMO window (what the US-101 half then starts from):",
      json.load(open(f"{o}/seq_sumo_quality.json"))["mixture"]["sigma_scale"])
m = json.load(open(f"{o}/us101_quality_mixture.json"))["mixture"]
print("US-101 after both halves: sigma scale", m["sigma_scale"], "steps", m["steps"])
for r in m["regimes"]:
    print(f"  {r['lane_band']:>6} {r['speed_band']:>6}: network {r['network']} cv {r['cv']} decay {r['decay']} idm {r['idm']}")
PYEOF
