#!/usr/bin/env bash
# The alerts against what happened (the figures of docs/alerts.md): SUMO incident runs
# (`deeptrack_train.sumo_incidents`: a stopped vehicle, sudden braking in dense traffic, a crew in
# an open lane, free flow; built if missing) replayed through the release daemon at --speed max,
# each with its own config (its zone), twice: alerts from the served predictions (shipped config)
# and from constant velocity (alerts.predictor = "cv", the baseline). `deeptrack replay
# --conflicts --zones-config` scores each run; the table pools the runs of the plan.
#   PLAN=dev scripts/alerts-check.sh       # the runs thresholds may be chosen on
#   scripts/alerts-check.sh                # the held-out runs (other seeds, EIDM/CACC drivers)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
bash scripts/setup-python.sh
PLAN=${PLAN:-holdout}
OUT=${OUT:-/tmp/alerts-$PLAN}
DATA=training/data/incidents/$PLAN
mkdir -p "$OUT"
PY=training/.venv/bin/python
[ -f "$DATA/freeflow_s$([ "$PLAN" = dev ] && echo 302 || echo 313).json" ] \
  || $PY -m deeptrack_train.sumo_incidents --plan "$PLAN" --out "$DATA"
cargo build --release --locked --bin deeptrack
BIN=target/release/deeptrack
PORT=${PORT:-18083}
URL=http://127.0.0.1:$PORT
stop() { kill "${PID:-}" 2>/dev/null || true; wait "${PID:-}" 2>/dev/null || true; }
trap stop EXIT
for csv in "$DATA"/*_s*[0-9].csv; do
  name=$(basename "$csv" .csv)
  for predictor in served cv; do
    DEEPTRACK_ALERTS_PREDICTOR=$predictor $BIN serve --config "$DATA/$name.toml" \
      --listen 127.0.0.1:$PORT > "$OUT/daemon-$name-$predictor.log" 2>&1 &
    PID=$!
    for _ in $(seq 100); do curl -sf $URL/readyz >/dev/null && break; sleep 0.2; done
    $BIN replay "$csv" --url $URL --conflicts "$DATA/$name.conflicts.csv" \
      --zones-config "$DATA/$name.toml" --json "$OUT/$name-$predictor.json" > /dev/null
    stop
  done
done
$PY - "$OUT" <<'PYEOF'
import glob, json, sys
from collections import defaultdict
o = sys.argv[1]
pool = defaultdict(lambda: defaultdict(float))
leads = defaultdict(list)
braking_leads = defaultdict(list)
for f in sorted(glob.glob(f"{o}/*-*.json")):
    name, predictor = f.rsplit("/", 1)[1][:-5].rsplit("-", 1)
    kind = name.split("_s")[0]
    a = json.load(open(f))["alerts"]
    for k in ("n_conflicts", "n_recalled", "n_conflict_alerts", "n_true_alerts", "false_alarms",
              "n_zone_entries", "n_zone_entries_alerted_2s", "n_braking_events", "n_braking_alerted",
              "n_braking_alerted_1s", "n_braking_alerts", "n_braking_true_alerts"):
        pool[predictor][k] += a[k]
    if kind == "freeflow":
        pool[predictor]["ff_alarms"] += a["false_alarms"]
        pool[predictor]["ff_minutes"] += a["vehicle_minutes"]
    pool[predictor]["minutes"] += a["vehicle_minutes"]
    leads[predictor] += a["leads_s"]
    braking_leads[predictor] += a["braking_leads_s"]
    print(f"{name:14s} {predictor:6s} conflicts {a['n_recalled']}/{a['n_conflicts']}  lead {a['lead_s_median']:.2f} s"
          f"  alerts {a['n_conflict_alerts']} true {a['n_true_alerts']}  zone {a['n_zone_entries_alerted_2s']}/{a['n_zone_entries']}"
          f"  braking {a['n_braking_alerted']}/{a['n_braking_events']} (>= 1 s {a['n_braking_alerted_1s']}), alerts {a['n_braking_alerts']} true {a['n_braking_true_alerts']}"
          f"  raised {a['raised']}")
def med_of(v):
    v = sorted(v)
    return v[len(v) // 2] if v else 0.0
print("\n| alerts from | conflicts TTC <= 1.5 s recalled | median lead | precision | F1 | false alarms / 100 veh-min (free flow) | (all runs) | zone entries alerted >= 2 s before |")
print("|---|---|---|---|---|---|---|---|")
for p, s in pool.items():
    r = s["n_recalled"] / max(s["n_conflicts"], 1)
    pr = s["n_true_alerts"] / max(s["n_conflict_alerts"], 1)
    f1 = 2 * r * pr / (r + pr) if r + pr else 0.0
    ls = sorted(leads[p])
    med = ls[len(ls) // 2] if ls else 0.0
    print(f"| {p} | {int(s['n_recalled'])} of {int(s['n_conflicts'])} ({r:.3f}) | {med:.2f} s | {pr:.3f} | {f1:.3f} | "
          f"{100 * s['ff_alarms'] / max(s['ff_minutes'], 1e-9):.3f} | {100 * s['false_alarms'] / max(s['minutes'], 1e-9):.3f} | "
          f"{int(s['n_zone_entries_alerted_2s'])} of {int(s['n_zone_entries'])} ({s['n_zone_entries_alerted_2s'] / max(s['n_zone_entries'], 1):.3f}) |")
print("\n| alerts from | hard brakings alerted by the tick that measures it | >= 1 s before | median lead | braking alerts | precision |")
print("|---|---|---|---|---|---|")
for p, s in pool.items():
    n = max(s["n_braking_events"], 1)
    print(f"| {p} | {int(s['n_braking_alerted'])} of {int(s['n_braking_events'])} ({s['n_braking_alerted'] / n:.3f}) | "
          f"{int(s['n_braking_alerted_1s'])} ({s['n_braking_alerted_1s'] / n:.3f}) | {med_of(braking_leads[p]):.2f} s | {int(s['n_braking_alerts'])} | "
          f"{s['n_braking_true_alerts'] / max(s['n_braking_alerts'], 1):.3f} |")
PYEOF
