#!/usr/bin/env bash
# Debian packages the test suite drives as real parts: Mosquitto (the MQTT bridge's broker),
# Chromium (the web map's browser test), SDCC and its simulator s51 (the firmware codec built
# for and run on the CC2530's 8051 core).
# Installs what is missing when run as root (CI is); otherwise says what to install.
set -euo pipefail
need=()
command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ] || need+=(mosquitto)
command -v mosquitto_sub >/dev/null 2>&1 || need+=(mosquitto-clients)
command -v sdcc >/dev/null 2>&1 || need+=(sdcc)
command -v s51 >/dev/null 2>&1 || need+=(sdcc-ucsim)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
command -v chromedriver >/dev/null 2>&1 || need+=(chromium-driver)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ]; then
  echo "system packages missing: ${need[*]} (as root: apt-get install ${need[*]})" >&2
  exit 0
fi
echo "installing system packages: ${need[*]}" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
