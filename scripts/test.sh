#!/usr/bin/env bash
# The test command (README): everything CI checks, on a bare machine, no hardware.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
cargo test --workspace
echo "test: cargo test --workspace took $((SECONDS - start)) s"
# Deployment: unit + install script checks, the aarch64 xnavd (one build, glibc <= 2.27, run
# under qemu), the RealSense backend against the pyrealsense2 wheel's librealsense. Steps whose
# tools are missing are skipped with the reason (scripts/setup.sh installs them all).
./scripts/test-deploy.sh
