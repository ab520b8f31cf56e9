#!/usr/bin/env bash
# Debian's Chromium, for the dashboard's browser test (tests/test_serve_browser.py, driven by
# Playwright for Python with executable_path: Playwright's own browser download is not
# reachable here). Installs it if /usr/bin/chromium is missing; idempotent, one line.
set -euo pipefail
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo -n"
if command -v chromium >/dev/null 2>&1; then
    echo "chromium-install: $(command -v chromium) found"
    exit 0
fi
printf 'chromium-install: apt-get install chromium ... '
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium >/tmp/chromium-install.log 2>&1 \
    || { $SUDO apt-get update -q >>/tmp/chromium-install.log 2>&1 && \
         $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends chromium \
             >>/tmp/chromium-install.log 2>&1; } \
    || { echo "FAIL (see /tmp/chromium-install.log)"; exit 1; }
echo "ok"
