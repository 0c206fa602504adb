#!/usr/bin/env bash
# System libraries for headless rendering (OSMesa) — installed only when we are root and
# they are missing; otherwise prints what to install.
set -euo pipefail
need=()
for pkg in libosmesa6 libgl1; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
else
  echo "headprep: please install: ${need[*]} (e.g. sudo apt-get install ${need[*]})" >&2
  echo "headprep: without them rendering falls back to the embree ray caster" >&2
fi
