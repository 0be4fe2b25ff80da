#!/usr/bin/env bash
# xnav-policy's own tests (forward vs tract, golden vectors from shap, loading, zero
# allocations) built for aarch64 and run under qemu-aarch64: the Jetson's arithmetic (NEON
# `mul_add` through the generic kernels; the x86-64 AVX2 kernels are not in that build).
# Not part of the README's test command: a cold aarch64 dev build of tract takes ~8 min here
# and the tests ~4 min under qemu. Run it after changing firmware/policy/src/kernels/ or
# engine.rs.
#
# Needs what scripts/setup.sh installs (cargo-zigbuild, zig, the rust target, qemu-user,
# libc6-arm64-cross). Uses target/cross, like scripts/build-aarch64.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
TARGET=aarch64-unknown-linux-gnu
export CARGO_TARGET_DIR="${XNAV_CROSS_TARGET_DIR:-${CARGO_TARGET_DIR:-target}/cross}"
SYSROOT="${XNAV_AARCH64_SYSROOT:-/usr/aarch64-linux-gnu}"
command -v qemu-aarch64 >/dev/null || { echo "test-aarch64-policy: qemu-aarch64 missing (scripts/setup.sh)" >&2; exit 2; }

bins="$(nice -n 10 cargo zigbuild --target "$TARGET" -p xnav-policy --tests --message-format=json-render-diagnostics |
    python3 -c '
import json, sys
for line in sys.stdin:
    try:
        d = json.loads(line)
    except ValueError:
        continue
    if d.get("reason") == "compiler-artifact" and d.get("executable") and d["profile"]["test"]:
        print(d["executable"])
')"
[ -n "$bins" ] || { echo "test-aarch64-policy: no test binaries built" >&2; exit 1; }
fail=0
cd firmware/policy
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
for b in $bins; do
    echo "test-aarch64-policy: $(basename "$b")"
    rc=0
    qemu-aarch64 -L "$SYSROOT" "$b" --test-threads=1 >"$log" 2>&1 || rc=$?
    grep -E "^test |test result|panicked|left:|right:" "$log" || true
    [ "$rc" -eq 0 ] || fail=1
done
[ "$fail" -eq 0 ] && echo "test-aarch64-policy: all passed under qemu-aarch64" || { echo "test-aarch64-policy: FAILED" >&2; exit 1; }
