#!/usr/bin/env bash
# The test command (README): everything CI checks, on a bare machine, no hardware.
set -euo pipefail
cd "$(dirname "$0")/.."
# Deployment first: unit + install script checks, the aarch64 xnavd (one deploy build, glibc
# <= 2.27, run under qemu), the RealSense backend against the pyrealsense2 wheel's
# librealsense. Steps whose tools are missing are skipped with the reason (scripts/setup.sh
# installs them all). First, because the HIL tests also fly that aarch64 binary under qemu.
./scripts/test-deploy.sh
AARCH64_PATH_FILE="${CARGO_TARGET_DIR:-target}/xnav-aarch64-xnavd.path"
if [ -s "$AARCH64_PATH_FILE" ]; then
    XNAV_AARCH64_XNAVD="$(cat "$AARCH64_PATH_FILE")"
    export XNAV_AARCH64_XNAVD
fi
echo "test: deploy checks done at $SECONDS s; cargo test --workspace follows"
cargo test --workspace
