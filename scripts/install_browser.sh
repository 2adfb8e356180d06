#!/usr/bin/env bash
# Install Debian's Chromium for the viewer's browser test (tests/test_viewer.py) when no Chromium is present.
# Needs root and apt-get (as CI has: a fresh Debian 12 machine); elsewhere it says so and leaves the test to skip.
# Usage: bash scripts/install_browser.sh        (does nothing when chromium is already installed)
set -euo pipefail
for name in chromium chromium-browser; do
  if command -v "$name" >/dev/null 2>&1; then
    echo "chromium: $(command -v "$name") present"
    exit 0
  fi
done
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "chromium: not found, and apt-get as root is not available here; the viewer's browser test will be skipped"
  exit 0
fi
echo "chromium: installing Debian's chromium"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -q --no-install-recommends chromium
chromium --version || true
