#!/usr/bin/env bash
# Installs every Debian package the full build (features aravis,v4l) and the
# test suite need: libaravis + its fake GigE camera, libclang for v4l's
# bindgen, Xvfb + Mesa lavapipe for the projector window tests, the Xorg dummy
# driver for multi-monitor tests, and systemd-analyze for the unit checks.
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
  systemd
