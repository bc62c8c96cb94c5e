#!/usr/bin/env bash
# Installs dishwash and what it needs on a fresh Debian machine.
#   scripts/install.sh        the package
#   scripts/install.sh test   the package and its test tools
# open3d needs the system library libusb-1.0 to import; install it when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! python3 -c "import ctypes.util, sys; sys.exit(not ctypes.util.find_library('usb-1.0'))"; then
  echo "installing libusb-1.0-0 (needed by open3d)" >&2
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi
extra=""
[ "${1:-}" = "test" ] && extra="[test]"
python3 -m pip install -q --disable-pip-version-check -e ".${extra}"
