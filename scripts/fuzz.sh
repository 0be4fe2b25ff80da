#!/usr/bin/env bash
# Coverage-guided fuzzing of xnav's external inputs (fuzz/, cargo-fuzz + libFuzzer).
#
#   scripts/fuzz.sh [--seconds N] [TARGET]
#
# Builds the fuzz targets, then runs each one (or only TARGET) for N seconds (default 30)
# on its committed seed corpus fuzz/corpus/<target>/ plus what earlier runs found
# (fuzz/target/corpus/<target>/, not committed). Prints exactly one JSON line per target
# on stdout:
#   {"target": "<name>", "execs": <int>, "crashes": <int>}
# (execs from libFuzzer's final stats); everything else goes to stderr, libFuzzer's own
# output to fuzz/target/logs/<target>.log. Exit status 1 if any target crashed (the
# input is saved under fuzz/artifacts/<target>/: reproduce with
# `fuzz/target/x86_64-unknown-linux-gnu/release/<target> <file>`), 2 on a usage or build
# error.
#
# Build: release (-O) with debug assertions and overflow checks (-a), SanitizerCoverage
# instrumentation, no sanitizer (-s none): the plain stable compiler builds that (ASan needs
# -Zsanitizer, a nightly-only flag, i.e. RUSTC_BOOTSTRAP=1), and the targets exercise safe
# Rust, where ASan has little to add to Rust's own bounds and overflow checks. 16 codegen
# units instead of cargo-fuzz's default of one, for a faster cold build (it is built from
# scratch in CI; about 23 CPU-minutes with 16, measured here).
set -euo pipefail
cd "$(dirname "$0")/.."

TARGETS=(mavlink_rx camera_datagram onnx_loader flight_log config)
seconds=30
only=""
while [ $# -gt 0 ]; do
    case "$1" in
        --seconds)
            [ $# -ge 2 ] || { echo "fuzz.sh: --seconds needs a number" >&2; exit 2; }
            seconds=$2
            shift 2
            ;;
        --seconds=*) seconds=${1#--seconds=}; shift ;;
        -h | --help) sed -n '2,21p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "fuzz.sh: unknown option $1 (try --help)" >&2; exit 2 ;;
        *)
            [ -z "$only" ] || { echo "fuzz.sh: one target at most" >&2; exit 2; }
            only=$1
            shift
            ;;
    esac
done
if ! [[ "$seconds" =~ ^[0-9]+$ ]] || [ "$seconds" -lt 1 ]; then
    echo "fuzz.sh: --seconds must be a whole number >= 1, got '$seconds'" >&2
    exit 2
fi
if [ -n "$only" ]; then
    found=""
    for t in "${TARGETS[@]}"; do [ "$t" = "$only" ] && found=1; done
    [ -n "$found" ] || { echo "fuzz.sh: unknown target '$only' (targets: ${TARGETS[*]})" >&2; exit 2; }
    TARGETS=("$only")
fi
if ! command -v cargo-fuzz >/dev/null; then
    echo "fuzz.sh: cargo-fuzz is not installed (scripts/setup.sh installs it)" >&2
    exit 2
fi

BUILD_FLAGS=(-O --debug-assertions --sanitizer none --codegen-units 16)
cd fuzz
build_start=$SECONDS
build_args=("${BUILD_FLAGS[@]}")
[ -n "$only" ] && build_args+=("$only")
if ! cargo fuzz build "${build_args[@]}" >&2; then
    echo "fuzz.sh: the fuzz build failed" >&2
    exit 2
fi
echo "fuzz.sh: build took $((SECONDS - build_start)) s" >&2

bin_dir=target/x86_64-unknown-linux-gnu/release
mkdir -p target/logs
any_crash=0
for t in "${TARGETS[@]}"; do
    mkdir -p "target/corpus/$t" "artifacts/$t"
    log="target/logs/$t.log"
    before=$(find "artifacts/$t" -type f | wc -l)
    rc=0
    # The first directory receives new inputs; the committed seeds are only read.
    "$bin_dir/$t" "target/corpus/$t" "corpus/$t" \
        -max_total_time="$seconds" -print_final_stats=1 -timeout=20 -rss_limit_mb=4096 \
        -artifact_prefix="artifacts/$t/" >"$log" 2>&1 || rc=$?
    after=$(find "artifacts/$t" -type f | wc -l)
    crashes=$((after - before))
    if [ "$rc" -ne 0 ] && [ "$crashes" -eq 0 ]; then
        crashes=1 # died without leaving an input (e.g. killed): still a failure
    fi
    execs=$(sed -n 's/^stat::number_of_executed_units: *\([0-9]*\).*/\1/p' "$log" | tail -n 1)
    printf '{"target": "%s", "execs": %d, "crashes": %d}\n' "$t" "${execs:-0}" "$crashes"
    if [ "$crashes" -gt 0 ]; then
        any_crash=1
        echo "fuzz.sh: $t crashed (exit $rc); see fuzz/$log and fuzz/artifacts/$t/" >&2
        grep -m 3 -E "panicked|ERROR|SUMMARY" "$log" >&2 || true
    fi
done
exit "$any_crash"
