#!/usr/bin/env bash
# open3d's wheel links libusb-1.0 (Debian package libusb-1.0-0): without it `import open3d` fails.
set -eu
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  echo "installing libusb-1.0-0 (needed by open3d)"
  (apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1) || (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null)
else
  echo "open3d needs the system library libusb-1.0. Run:  sudo apt-get install -y libusb-1.0-0" >&2
  exit 1
fi
