#!/usr/bin/env bash
# A 5 s stall of the daemon (SIGSTOP/SIGCONT, as a VM pause does) while a tracker streams 20 vehicles
# at 10 Hz: no track may be evicted, and predictions resume (issue 10). Prints the counters; exits 1
# on failure.   scripts/stall-check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-rust.sh
PORT=${PORT:-18300}
cargo build --release --locked --bin deeptrack
DEEPTRACK_LISTEN=127.0.0.1:$PORT target/release/deeptrack serve 2>/tmp/deeptrack-stall.log &
PID=$!
trap 'kill -CONT $PID 2>/dev/null; kill $PID 2>/dev/null || true' EXIT
for _ in $(seq 100); do curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null && break; sleep 0.1; done
python3 - "$PORT" "$PID" <<'PY'
import json, os, signal, sys, threading, time, urllib.request
port, pid = sys.argv[1], int(sys.argv[2])
base = f"http://127.0.0.1:{port}"
def post(t):
    body = json.dumps([{"id": f"v{k}", "t": t, "x": 1.8 + 3.66 * (k % 5), "y": 20.0 * k + 25.0 * t}
                       for k in range(20)]).encode()
    req = urllib.request.Request(base + "/v1/tracks", body, {"content-type": "application/json"})
    return urllib.request.urlopen(req, timeout=30).status
def get(path):
    return urllib.request.urlopen(base + path, timeout=30).read().decode()
def metric(name):
    for line in get("/metrics").splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            return float(line.rsplit(" ", 1)[1])
    raise SystemExit(f"{name} missing")
t0 = time.time()
# the tracker keeps its own sensor clock; while the daemon is stopped its requests wait in the socket
stop_at, cont_at = 6.0, 11.0
threading.Timer(stop_at, lambda: os.kill(pid, signal.SIGSTOP)).start()
threading.Timer(cont_at, lambda: os.kill(pid, signal.SIGCONT)).start()
k = 0
while True:
    t = k * 0.1
    if t > 16.0:
        break
    time.sleep(max(0.0, t0 + t - time.time()))
    post(100.0 + t)   # blocks during the stall, then catches up
    k += 1
time.sleep(0.5)
tick = json.loads(get("/v1/predictions"))
stale = metric('deeptrack_evictions_total{reason="stale"}')
skipped = metric("deeptrack_ticks_skipped_total")
print(f"stall {cont_at - stop_at:.0f} s: stale evictions {stale:.0f}, ticks skipped {skipped:.0f}, "
      f"tracked {tick['tracked']}, predicted at t0 = {tick['t0']:.1f}: {len(tick['predictions'])}")
ok = stale == 0 and tick["tracked"] == 20 and len(tick["predictions"]) == 20
print("ok" if ok else "FAILED")
sys.exit(0 if ok else 1)
PY
