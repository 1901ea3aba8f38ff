#!/usr/bin/env bash
# Headless Chromium and its WebDriver for the viewer's browser test (make test-viewer): Debian's packages
# chromium and chromium-driver (/usr/bin/chromium, /usr/bin/chromedriver), installed only when missing.
set -euo pipefail
if [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
if ! command -v apt-get >/dev/null; then
  echo "setup_browser: no apt-get; install Chromium and a matching chromedriver, then set" \
       "LIFTGS_CHROMIUM and LIFTGS_CHROMEDRIVER to their paths" >&2
  exit 1
fi
$SUDO apt-get install -y -q chromium chromium-driver >/dev/null || {
  $SUDO apt-get update -q >/dev/null && $SUDO apt-get install -y -q chromium chromium-driver >/dev/null
}
/usr/bin/chromium --version
