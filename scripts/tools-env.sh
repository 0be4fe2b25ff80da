# Sourced by the scripts that need a tool from the venv scripts/setup.sh makes (run from the
# repository root). The venv holds the PyPI tools: ziglang (zig, the linker of
# cargo-zigbuild) and the pip that downloads wheels, so nothing goes into the system Python
# (PEP 668). Only these tools are pointed at it: python3 on PATH stays the user's own.
XNAV_VENV="${XNAV_VENV:-$PWD/.venv}"
# Python for pip and ziglang: the venv's, else python3 (a machine that has them elsewhere).
XNAV_PY="python3"
if [ -x "$XNAV_VENV/bin/python3" ]; then XNAV_PY="$XNAV_VENV/bin/python3"; fi
# cargo-zigbuild runs `$CARGO_ZIGBUILD_PYTHON_PATH -m ziglang` when no `zig` is on PATH.
if [ -z "${CARGO_ZIGBUILD_PYTHON_PATH:-}" ] && "$XNAV_PY" -m ziglang version >/dev/null 2>&1; then
    export CARGO_ZIGBUILD_PYTHON_PATH="$XNAV_PY"
fi
# Whether zig is there in either form.
have_zig() {
    command -v zig >/dev/null || "${CARGO_ZIGBUILD_PYTHON_PATH:-python3}" -m ziglang version >/dev/null 2>&1
}
