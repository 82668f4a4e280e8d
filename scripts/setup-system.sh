#!/usr/bin/env bash
# Installs the Debian packages of the servers the tests talk to for real: Prometheus and promtool
# (tests/monitoring.rs) and Mosquitto (tests/mqtt.rs). The tests start their own instances on free
# loopback ports, so no system service is needed. Idempotent: installs only what is missing.
set -euo pipefail
need=()
command -v promtool >/dev/null && command -v prometheus >/dev/null || need+=(prometheus)
command -v mosquitto >/dev/null || [ -x /usr/sbin/mosquitto ] || need+=(mosquitto)
if [ ${#need[@]} -eq 0 ]; then
  echo "system packages ready: prometheus, mosquitto"
  exit 0
fi
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
echo "installing Debian packages: ${need[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
echo "system packages ready: ${need[*]} installed"
