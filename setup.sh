#!/usr/bin/env bash
# Sets everything up on a fresh Debian machine with Python >= 3.10, then runs `sensor-slam demo`.
#   bash setup.sh             # venv in .venv, install, demo
#   bash setup.sh --no-demo   # install only
set -euo pipefail
cd "$(dirname "$0")"

# open3d needs libusb-1.0 at import time (Debian package libusb-1.0-0).
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: warning: libusb-1.0-0 is missing and we are not root; run: sudo apt-get install libusb-1.0-0" >&2
  fi
fi

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3.12 python3.10 python3; do command -v "$c" >/dev/null && { PY=$c; break; }; done
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -m pip install -q -e '.[test]' 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import gtsam, numpy, scipy, matplotlib, open3d, kiss_icp, tqdm, factors, slam" \
  || { echo "setup: install failed" >&2; exit 1; }

if [ "${1:-}" != "--no-demo" ]; then
  mkdir -p out
  .venv/bin/sensor-slam demo --out out
fi
