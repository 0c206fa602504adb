#!/usr/bin/env bash
# System packages, installed only when we are root and they are missing; otherwise prints
# what to install:
#   libosmesa6, libgl1  headless rendering (OSMesa)
#   chromium            the report's browser test (tests/report/test_report_browser.py),
#                       unless a Chromium / Chrome binary is already on PATH
set -euo pipefail
need=()
for pkg in libosmesa6 libgl1; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if ! command -v chromium >/dev/null && ! command -v chromium-browser >/dev/null \
  && ! command -v google-chrome >/dev/null && ! command -v google-chrome-stable >/dev/null; then
  dpkg -s chromium >/dev/null 2>&1 || need+=(chromium)
fi
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
else
  echo "headprep: please install: ${need[*]} (e.g. sudo apt-get install ${need[*]})" >&2
  echo "headprep: without libosmesa6 rendering falls back to the embree ray caster;" \
    "without chromium the report's browser test is skipped" >&2
fi
