#!/usr/bin/env bash
# Cross-build the shipping `xnavd` for the Jetson Nano (aarch64, JetPack 4 = glibc 2.27), no docker.
#
# Why zigbuild: Debian's aarch64-linux-gnu-gcc links fine, but against glibc 2.36, and the
# binary then refuses to start on the Jetson. `cargo zigbuild --target
# aarch64-unknown-linux-gnu.2.27` links with `zig cc` against glibc 2.27 stubs instead.
# cargo-zigbuild finds zig on PATH or, failing that, as `python3 -m ziglang` (the PyPI package
# `ziglang`), here the venv's python (scripts/tools-env.sh); scripts/setup.sh installs both.
#
# One build, the deploy profile (fat LTO, panic=abort), nice'd so that the other builds on this
# 2-core machine are not starved; then the glibc gate. Prints the binary's path last.
#
# Usage: scripts/build-aarch64.sh [cargo args...]       e.g. --features realsense (needs an
#        aarch64 librealsense2 for pkg-config: on the Jetson itself, or in the Cross.toml image)
# Env:   XNAV_GLIBC (2.27), XNAV_PROFILE (deploy), XNAV_CROSS_TARGET_DIR (target/cross: its
#        own target dir, so a cross build holds no lock on the host builds' `target/` and can
#        run beside them; .ci/run starts it in the background while clippy and tests build)
set -euo pipefail
cd "$(dirname "$0")/.."

GLIBC="${XNAV_GLIBC:-2.27}"
PROFILE="${XNAV_PROFILE:-deploy}"
TARGET=aarch64-unknown-linux-gnu
export CARGO_TARGET_DIR="${XNAV_CROSS_TARGET_DIR:-${CARGO_TARGET_DIR:-target}/cross}"

die() { echo "build-aarch64: $*" >&2; exit 2; }
. scripts/tools-env.sh

command -v cargo-zigbuild >/dev/null || die "cargo-zigbuild missing (cargo install --locked cargo-zigbuild; or scripts/setup.sh)"
have_zig || die "zig missing (scripts/setup.sh installs ziglang into $XNAV_VENV)"
rustup target list --installed 2>/dev/null | grep -qx "$TARGET" ||
    die "rust target $TARGET missing (rustup target add $TARGET)"

echo "build-aarch64: cargo zigbuild --profile $PROFILE -p xnavd --bin xnavd --target $TARGET.$GLIBC $*" >&2
start=$(date +%s)
nice -n 10 cargo zigbuild --profile "$PROFILE" -p xnavd --bin xnavd --target "$TARGET.$GLIBC" "$@"
echo "build-aarch64: built in $(($(date +%s) - start)) s" >&2

# cargo-zigbuild strips the glibc suffix: the output is under the plain target triple.
BIN="$CARGO_TARGET_DIR/$TARGET/$PROFILE/xnavd"
[ -f "$BIN" ] || die "expected binary not found: $BIN"
scripts/check-glibc.sh "$BIN" "$GLIBC" >&2
echo "$BIN"
