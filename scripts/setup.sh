#!/usr/bin/env bash
# One-time set-up of a fresh Debian machine (12 or 13) for building and testing xnav (CI runs
# it first). Idempotent and cache-friendly: each step checks first and does nothing when its
# tool is already there (a second run takes about a second). Prints the seconds each step took.
#
# What and why:
#   apt   build-essential, pkg-config   the C linker and compiler of every Rust build
#         libudev-dev, libusb-1.0-0-dev  -sys crates (serial ports, librealsense)
#         git, curl, ca-certificates     clone, rustup's installer
#         python3, python3-venv         the venvs of the tools below and of scripts/test.sh
#         qemu-user, libc6-arm64-cross, libgcc-s1-arm64-cross   run the aarch64 xnavd here
#         binutils-aarch64-linux-gnu   objdump for scripts/check-glibc.sh
#         patchelf, libpython3.11       scripts/realsense-shim.sh (CI's librealsense; 3.11
#                                       is Debian 12's, so that check is skipped on 13)
#         systemd                       systemd-analyze for the unit's checks
#   rust  the toolchain of rust-toolchain.toml (rustup installs it with rustfmt, clippy and
#         the aarch64-unknown-linux-gnu target); without rustup: how to get it
#   venv  .venv (or $XNAV_VENV): ziglang (zig, the linker of cargo-zigbuild: glibc 2.27 for
#         the Jetson) and the pip that scripts/realsense-shim.sh downloads with; no system pip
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
    build-essential pkg-config libudev-dev libusb-1.0-0-dev
    git curl ca-certificates python3 python3-venv
    qemu-user libc6-arm64-cross libgcc-s1-arm64-cross binutils-aarch64-linux-gnu
    patchelf
    systemd
)
# Installed where the release has them (Debian 13 has no libpython3.11).
APT_OPTIONAL=(libpython3.11)
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
step "apt packages"
missing=()
for p in "${APT_PACKAGES[@]}"; do installed "$p" || missing+=("$p"); done
optional=()
for p in "${APT_OPTIONAL[@]}"; do installed "$p" || optional+=("$p"); done
if [ ${#missing[@]} -gt 0 ] || [ ${#optional[@]} -gt 0 ]; then
    command -v apt-get >/dev/null || {
        echo "setup: apt-get not found: install ${missing[*]} ${optional[*]} with this system's package manager" >&2
        exit 1
    }
    $SUDO apt-get update -qq
    for p in "${optional[@]}"; do
        if apt-cache show "$p" >/dev/null 2>&1; then
            missing+=("$p")
        else
            echo "setup:   $p is not in this release's archive: skipped (the checks that need it say so)"
        fi
    done
    if [ ${#missing[@]} -gt 0 ]; then
        echo "setup:   installing ${missing[*]}"
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    fi
fi
done_step

# --- Rust: the toolchain of rust-toolchain.toml ----------------------------------------------------
RUST_VERSION="$(sed -n 's/^channel *= *"\(.*\)"/\1/p' rust-toolchain.toml)"
step "rust $RUST_VERSION (rust-toolchain.toml) with rustfmt, clippy, the aarch64 target"
if [ -x "$HOME/.cargo/bin/rustup" ] && ! command -v rustup >/dev/null; then
    export PATH="$HOME/.cargo/bin:$PATH"
fi
if ! command -v rustup >/dev/null; then
    found="none"
    if command -v rustc >/dev/null; then found="$(rustc --version) without rustup"; fi
    cat >&2 <<MSG
setup: xnav is built with Rust $RUST_VERSION (rust-toolchain.toml) through rustup; found: $found.
Debian's own rustc/cargo packages are older than this and cannot read rust-toolchain.toml.
Install rustup (https://rustup.rs), then run this script again: it installs $RUST_VERSION
with rustfmt, clippy and the aarch64 target through rustup.

    curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh -s -- -y --default-toolchain none
    . "\$HOME/.cargo/env"
    ./scripts/setup.sh

MSG
    exit 1
fi
# The pinned toolchain with the file's components and targets (`rustup toolchain install`
# would re-download a present one, so only when something is missing).
toolchain_ready() {
    rustup run "$RUST_VERSION" rustc --version >/dev/null 2>&1 &&
        rustup +"$RUST_VERSION" component list --installed 2>/dev/null | grep '^clippy' >/dev/null &&
        rustup +"$RUST_VERSION" component list --installed 2>/dev/null | grep '^rustfmt' >/dev/null &&
        rustup +"$RUST_VERSION" target list --installed 2>/dev/null | grep -x aarch64-unknown-linux-gnu >/dev/null
}
if ! toolchain_ready && ! out="$(rustup toolchain install "$RUST_VERSION" --profile minimal --component rustfmt \
    --component clippy --target aarch64-unknown-linux-gnu 2>&1)"; then
    echo "$out" >&2
    exit 1
fi
have="$(rustc --version | awk '{print $2}')"
if [ "$have" != "$RUST_VERSION" ]; then
    echo "setup: rustc here is $have, not $RUST_VERSION: a RUSTUP_TOOLCHAIN or 'rustup override' wins over rust-toolchain.toml (rustup show active-toolchain)" >&2
    exit 1
fi
rustc --version
done_step

# --- the tools venv: zig (PyPI ziglang) -----------------------------------------------------------
# cargo-zigbuild takes `zig` from PATH or, failing that, runs `$CARGO_ZIGBUILD_PYTHON_PATH -m
# ziglang`; scripts/tools-env.sh points that at this venv.
XNAV_VENV="${XNAV_VENV:-$PWD/.venv}"
step "tools venv $XNAV_VENV: ziglang==$ZIGLANG_VERSION"
if [ ! -x "$XNAV_VENV/bin/python3" ]; then
    python3 -m venv "$XNAV_VENV" || {
        echo "setup: python3 -m venv failed: on Debian it needs python3-venv (apt-get install python3-venv)" >&2
        exit 1
    }
fi
if [ "$("$XNAV_VENV/bin/python3" -m ziglang version 2>/dev/null || true)" != "$ZIGLANG_VERSION" ]; then
    "$XNAV_VENV/bin/python3" -m pip install --quiet --disable-pip-version-check "ziglang==$ZIGLANG_VERSION"
fi
"$XNAV_VENV/bin/python3" -m ziglang version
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
