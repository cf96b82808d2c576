#!/usr/bin/env bash
# Install everything woundscan needs on a fresh Debian machine: system packages, then a Python
# virtual environment in .venv/ at the repository root with woundscan and its test tools.
# Safe to re-run; it only does work that is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

SYSTEM_PACKAGES=(
  libusb-1.0-0          # open3d's wheel links it
  libgomp1              # open3d / scikit-learn OpenMP
  python3-venv
  # Gen3 vision module over RTSP (drivers/realsense/rtsp.py) and the loopback RTSP test server
  gstreamer1.0-tools gstreamer1.0-plugins-base gstreamer1.0-plugins-good  # rtspsrc, rtph264depay, rtpgstpay/depay
  gstreamer1.0-plugins-bad        # h264parse, openh264dec
  gstreamer1.0-libav              # avdec_h264
  gstreamer1.0-plugins-ugly       # x264enc (test server's encoder)
  gstreamer1.0-rtsp               # gst-rtsp-server library
  gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0 gir1.2-gst-rtsp-server-1.0
  # the reports' browser test (tests/test_report_browser.py): headless Chromium and a text font
  chromium fonts-liberation
  # building PyGObject (pip, no wheel) in the venv
  libgirepository1.0-dev libcairo2-dev pkg-config gcc python3-dev
)

need_apt=0
for p in "${SYSTEM_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need_apt=1
done
if [ "$need_apt" = 1 ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  echo "bootstrap: installing system packages: ${SYSTEM_PACKAGES[*]}"
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${SYSTEM_PACKAGES[@]}"
fi

PY=${PYTHON:-python3}
if ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "bootstrap: woundscan needs Python >= 3.11, $PY is $("$PY" --version 2>&1)" >&2
  exit 1
fi
if [ ! -x .venv/bin/python ]; then
  echo "bootstrap: creating .venv with $("$PY" --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.woundscan-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ requirements.lock -nt "$stamp" ]; then
  # Exactly what requirements.lock names, each file checked against its hash (make lock updates it);
  # woundscan itself is then built from the locked setuptools, without reaching for anything else.
  echo "bootstrap: installing the locked dependencies (requirements.lock) and woundscan into .venv"
  .venv/bin/python -m pip install -q --require-hashes --no-deps -r requirements.lock
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
  .venv/bin/python -m pip check
  touch "$stamp"
fi

# Bytecode for woundscan's own packages. Where PYTHONDONTWRITEBYTECODE is set (CI images often set
# it) Python never caches it, so every process a scan or the tests start (daemon, NBV worker, arm
# server, sensor renderer, each CLI call) would compile these modules from source again. Python
# still reads the files it finds, and ignores one whose source changed since.
.venv/bin/python -m compileall -q -j 0 acquisition drivers mocks nbv safety bench > /dev/null
