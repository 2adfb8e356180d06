#!/usr/bin/env bash
# Install Debian's Chromium for the viewer's browser test (tests/test_viewer.py) when no Chromium is present.
# Needs apt-get and root, or passwordless sudo (`sudo -n`) when not root. Where neither is available it says so
# and leaves the browser test to skip, or to FAIL when O2V_REQUIRE_BROWSER=1 (as .ci/run sets).
# Usage: bash scripts/install_browser.sh        (does nothing when chromium is already installed)
set -euo pipefail
for name in chromium chromium-browser; do
  if command -v "$name" >/dev/null 2>&1; then
    echo "chromium: $(command -v "$name") present"
    exit 0
  fi
done
outcome="skipped"
if [ "${O2V_REQUIRE_BROWSER:-}" = "1" ]; then
  outcome="FAIL (O2V_REQUIRE_BROWSER=1)"
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "chromium: not found, and apt-get is not available here; the viewer's browser test will be $outcome" >&2
  exit 0
fi
if [ "$(id -u)" = "0" ]; then
  as_root=()
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
  as_root=(sudo -n)
else
  echo "chromium: not found, and neither root nor passwordless sudo is available to apt-get it; the viewer's" \
    "browser test will be $outcome" >&2
  exit 0
fi
echo "chromium: installing Debian's chromium${as_root[*]:+ (with ${as_root[*]})}"
${as_root[@]+"${as_root[@]}"} env DEBIAN_FRONTEND=noninteractive apt-get update -qq
${as_root[@]+"${as_root[@]}"} env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium
chromium --version || true
