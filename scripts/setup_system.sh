#!/usr/bin/env bash
# System libraries liftgs needs that pip cannot install: open3d loads libusb-1.0 at import.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing libusb-1.0-0 (needed by open3d)"
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
else
  echo "open3d needs the system library libusb-1.0-0. Install it, then rerun make:" >&2
  echo "    sudo apt-get install -y libusb-1.0-0" >&2
  exit 1
fi
