#!/usr/bin/env bash
# One-time set-up of a fresh Debian machine for building and testing xnav (CI runs it first).
# Idempotent and cache-friendly: each step checks first and does nothing when its tool is
# already there (a second run takes about a second). Prints the seconds each step took.
#
# What and why:
#   apt   pkg-config, libudev-dev, libusb-1.0-0-dev   -sys crates (serial ports, librealsense)
#         qemu-user, libc6-arm64-cross, libgcc-s1-arm64-cross   run the aarch64 xnavd here
#         binutils-aarch64-linux-gnu   objdump for scripts/check-glibc.sh
#         patchelf, libpython3.11       scripts/realsense-shim.sh (CI's librealsense)
#         systemd                       systemd-analyze for the unit's checks
#   rust  rustfmt, clippy, the aarch64-unknown-linux-gnu target
#   pip   ziglang (zig, the linker of cargo-zigbuild: glibc 2.27 for the Jetson)
#   cargo cargo-zigbuild, cargo-fuzz (scripts/fuzz.sh: builds the fuzz targets in fuzz/)
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi

# Versions known to work together here (zigbuild with `.2.27` -> binary needs <= GLIBC_2.27).
ZIGLANG_VERSION="0.17.1"
CARGO_ZIGBUILD_VERSION="0.24.1"
CARGO_FUZZ_VERSION="0.13.2"

step_start=0
step() { step_start=$(date +%s); echo "setup: $1"; }
done_step() { echo "setup:   ... $(($(date +%s) - step_start)) s"; }

# --- Debian packages --------------------------------------------------------------------------
APT_PACKAGES=(
    pkg-config libudev-dev libusb-1.0-0-dev
    qemu-user libc6-arm64-cross libgcc-s1-arm64-cross binutils-aarch64-linux-gnu
    patchelf libpython3.11
    systemd
)
step "apt packages"
missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "setup:   installing ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
done_step

# --- Rust components and targets ----------------------------------------------------------------
step "rust components and the aarch64 target"
rustup component add rustfmt clippy >/dev/null 2>&1 || true
if ! rustup target list --installed | grep -qx aarch64-unknown-linux-gnu; then
    rustup target add aarch64-unknown-linux-gnu
fi
done_step

# --- zig (PyPI) ---------------------------------------------------------------------------------
# cargo-zigbuild takes `zig` from PATH or, failing that, runs `python3 -m ziglang`.
step "zig (pip ziglang==$ZIGLANG_VERSION)"
if ! command -v zig >/dev/null && [ "$(python3 -m ziglang version 2>/dev/null || true)" != "$ZIGLANG_VERSION" ]; then
    python3 -m pip install --quiet --disable-pip-version-check "ziglang==$ZIGLANG_VERSION"
fi
if command -v zig >/dev/null; then zig version; else python3 -m ziglang version; fi
done_step

# --- cargo-zigbuild (crates.io) -------------------------------------------------------------------
step "cargo-zigbuild $CARGO_ZIGBUILD_VERSION"
if [ "$(cargo-zigbuild --version 2>/dev/null | awk '{print $2}')" != "$CARGO_ZIGBUILD_VERSION" ]; then
    # nice: a 2-core machine; the build of the tool itself takes ~2-3 minutes.
    nice -n 10 cargo install --locked --quiet "cargo-zigbuild@$CARGO_ZIGBUILD_VERSION"
fi
cargo-zigbuild --version
done_step

# --- cargo-fuzz (crates.io) ---------------------------------------------------------------------
step "cargo-fuzz $CARGO_FUZZ_VERSION"
if [ "$(cargo fuzz --version 2>/dev/null | awk '{print $2}')" != "$CARGO_FUZZ_VERSION" ]; then
    nice -n 10 cargo install --locked --quiet "cargo-fuzz@$CARGO_FUZZ_VERSION"
fi
cargo fuzz --version
done_step
