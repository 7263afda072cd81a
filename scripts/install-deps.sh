#!/usr/bin/env bash
# Installs every Debian package the full build (features aravis,v4l) and the
# test suite need: libaravis + its fake GigE camera, libclang for v4l's
# bindgen, Xvfb + Mesa lavapipe for the projector window tests, the Xorg dummy
# driver for multi-monitor tests, systemd-analyze for the unit checks,
# headless Chromium and chromedriver for the console's browser test,
# schemathesis (in a venv under /opt) to fuzz the HTTP API, and OpenEXR's
# Python bindings with numpy (another venv) for the Python example's test.
# Run as root on Debian 12. The demo (`cargo run --release -- demo`) needs none of it.
set -euo pipefail
export DEBIAN_FRONTEND=noninteractive
apt-get update -q
apt-get install -y -q --no-install-recommends \
  pkg-config \
  libaravis-dev libusb-1.0-0-dev aravis-tools aravis-tools-cli \
  libclang1-14 libclang-dev \
  xvfb xauth mesa-vulkan-drivers libvulkan1 x11-apps x11-xserver-utils \
  xserver-xorg-core xserver-xorg-video-dummy \
  systemd \
  chromium chromium-driver

# schemathesis (PyPI) fuzzes the HTTP API from its /openapi.json
# (tests/service/http_fuzz.rs); a venv, since Debian's Python is externally managed.
apt-get install -y -q --no-install-recommends python3 python3-venv
if ! /opt/schemathesis/bin/schemathesis --version 2>/dev/null | grep -q "4.32.5"; then
  python3 -m venv /opt/schemathesis
  /opt/schemathesis/bin/pip install -q "schemathesis==4.32.5"
fi

# The reference OpenEXR library's Python bindings and numpy, for the tested
# example that reads a session's estimate (examples/python/read_estimate.py).
if ! /opt/scatterscan-python/bin/python3 -c "import OpenEXR, numpy" 2>/dev/null; then
  python3 -m venv /opt/scatterscan-python
  /opt/scatterscan-python/bin/pip install -q "OpenEXR==3.5.3" "numpy==2.4.6"
fi
