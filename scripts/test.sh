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
# The control loop's crate reaches no I/O crate (its clippy.toml refuses the std clocks,
# files, sockets and threads; this refuses the crates that would bring them).
IO_CRATES='^(tokio|tokio-serial|mio|socket2|serialport|nix|libc|realsense-rust|tracing-journald) '
if cargo tree -p xnav-logic -e normal --prefix none | grep -E "$IO_CRATES"; then
    echo "test: xnav-logic depends on an I/O crate (above)" >&2
    exit 1
fi
cargo test --workspace
# `xnav bench` with tract's forward timed too (its `tract` feature; tract itself is built
# already, for the policy crate's own tests): only the xnav crate is compiled again.
cargo test --workspace --features xnav/tract --test explain_bench_cli bench

# The aarch64 deploy binary flown under qemu-aarch64 (a HIL test that `cargo test
# --workspace` lists as ignored): when the deploy checks built it and qemu and an arm64
# libc are here.
AARCH64_SYSROOT="${XNAV_AARCH64_SYSROOT:-/usr/aarch64-linux-gnu}"
if [ -z "${XNAV_AARCH64_XNAVD:-}" ]; then
    echo "test: SKIPPED aarch64 HIL flight: no aarch64 deploy binary was built (see the deploy checks above)"
elif ! command -v qemu-aarch64 >/dev/null; then
    echo "test: SKIPPED aarch64 HIL flight: qemu-aarch64 is not on PATH (qemu-user)"
elif [ ! -e "$AARCH64_SYSROOT/lib/ld-linux-aarch64.so.1" ]; then
    echo "test: SKIPPED aarch64 HIL flight: no arm64 libc in $AARCH64_SYSROOT (libc6-arm64-cross)"
else
    cargo test --workspace --test hil -- --ignored aarch64::
fi

# Real autopilot firmware: the SITL tests fly xnavd against the ArduCopter SITL binary and
# PX4 SITL (SIH) when they are at hand (XNAV_SITL_DIR, else ../shared/sitl beside the
# repository); `cargo test --workspace` lists them as ignored. Both start at once (~2 min).
SITL_DIR="${XNAV_SITL_DIR:-$(realpath -m ../shared/sitl)}"
SITL_TESTS=()
if [ -x "$SITL_DIR/arducopter" ] && [ -f "$SITL_DIR/copter.parm" ]; then
    SITL_TESTS+=(sitl_arducopter)
else
    echo "test: SKIPPED sitl_arducopter: no ArduCopter SITL binary at $SITL_DIR/arducopter (set XNAV_SITL_DIR)"
fi
if [ -x "$SITL_DIR/px4/bin/px4" ] && [ -d "$SITL_DIR/px4/etc" ]; then
    SITL_TESTS+=(sitl_px4)
else
    echo "test: SKIPPED sitl_px4: no PX4 SITL binary at $SITL_DIR/px4/bin/px4 (set XNAV_SITL_DIR)"
fi
if [ ${#SITL_TESTS[@]} -gt 0 ]; then
    echo "test: real autopilot SITL (${SITL_TESTS[*]}) at $SECONDS s"
    XNAV_SITL_DIR="$SITL_DIR" cargo test -p xnav-hil --test sitl -- --ignored --nocapture "${SITL_TESTS[@]}"
fi

# The training env: build the pyo3 module into a throw-away venv and run its Gymnasium
# smoke tests, the Stable-Baselines3 SubprocVecEnv test (SB3 brings torch: PyPI's wheel
# with its CUDA libraries, a 6 GB venv made in 2-5 min here; the CPU is all it uses), the
# explainer's shap plots, the MCAP export read back with the mcap reader, and the Ray
# path (sharded eval with the sim-harness binary the test build made, a Tune sweep) on a
# local 2-CPU Ray instance. Debug profile: reuses the test build's dependencies. The venv
# is remade when the list changes; XNAV_TEST_ENV=1 makes the tests of pinned packages fail
# instead of skip when one is missing.
echo "test: python env smoke test at $SECONDS s"
PYENV_DIR="$(realpath -m "${CARGO_TARGET_DIR:-target}/ci-pyenv")"
PY_REQS=("maturin>=1.5,<2" "gymnasium==1.4.0" "numpy==2.4.6" pytest "ray[tune]==2.61.0"
    "stable-baselines3==2.9.2" "torch==2.15.0" "tqdm==4.70.2" "mcap==1.6.0"
    "shap==0.51.0" "matplotlib==3.11.2")
if [ ! -x "$PYENV_DIR/bin/python" ] || [ "$(cat "$PYENV_DIR/reqs" 2>/dev/null)" != "${PY_REQS[*]}" ]; then
    python3 -m venv "$PYENV_DIR"
    "$PYENV_DIR/bin/pip" install --quiet --disable-pip-version-check "${PY_REQS[@]}"
    echo "${PY_REQS[*]}" > "$PYENV_DIR/reqs"
fi
(cd sim-harness/python && VIRTUAL_ENV="$PYENV_DIR" PATH="$PYENV_DIR/bin:$PATH" \
    maturin develop --quiet && XNAV_TEST_ENV=1 "$PYENV_DIR/bin/python" -m pytest -q tests)
echo "test: all done at $SECONDS s"
