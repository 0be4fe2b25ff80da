#!/usr/bin/env bash
# Instructions per explained tick (forward + head DeepSHAP + SHAP-CAM + text), per plain
# forward and per pixel-level DeepSHAP, counted by valgrind's callgrind: runs the
# `ticks` example with N1 and N2 iterations and divides the difference, so model loading
# and start-up cancel out. Target: <= 3 M instructions per explained tick.
#
#   scripts/callgrind_tick.sh [MODEL] [N1] [N2]
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL="${1:-models/test-actor.onnx}"
N1="${2:-20}"
N2="${3:-220}"
command -v valgrind >/dev/null || { echo "callgrind_tick: valgrind not installed (apt-get install valgrind)" >&2; exit 1; }
cargo build --release -q -p xnav-policy --example ticks
BIN="${CARGO_TARGET_DIR:-target}/release/examples/ticks"
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT
count() { # mode n -> total instructions
    valgrind --tool=callgrind --callgrind-out-file="$OUT/cg.$1.$2" "$BIN" "$MODEL" "$2" "$1" >/dev/null 2>"$OUT/log.$1.$2"
    grep -E '^(summary|totals):' "$OUT/cg.$1.$2" | head -1 | awk '{print $2}'
}
for mode in tick forward pixels; do
    a=$(count "$mode" "$N1")
    b=$(count "$mode" "$N2")
    per=$(( (b - a) / (N2 - N1) ))
    echo "{\"mode\": \"$mode\", \"instructions_per_call\": $per, \"n1\": $N1, \"n2\": $N2}"
done
