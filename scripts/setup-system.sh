#!/usr/bin/env bash
# Installs the Debian packages of the servers and tools the tests talk to for real: Prometheus and
# promtool (tests/monitoring.rs), Mosquitto (tests/mqtt.rs), headless Chromium with a font
# (tests/page.rs) and systemd-analyze (tests/deploy.rs). The tests start their own instances on
# free loopback ports, so no system service is needed. Idempotent: installs only what is missing.
set -euo pipefail
need=()
command -v promtool >/dev/null && command -v prometheus >/dev/null || need+=(prometheus)
command -v mosquitto >/dev/null || [ -x /usr/sbin/mosquitto ] || need+=(mosquitto)
command -v chromium >/dev/null || need+=(chromium)
[ -e /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || need+=(fonts-dejavu-core)
command -v curl >/dev/null || need+=(curl)
command -v systemd-analyze >/dev/null || need+=(systemd)
if [ ${#need[@]} -eq 0 ]; then
  echo "system packages ready: prometheus, mosquitto, chromium"
  exit 0
fi
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
echo "installing Debian packages: ${need[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
echo "system packages ready: ${need[*]} installed"
