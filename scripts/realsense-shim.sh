#!/usr/bin/env bash
# Make a linkable librealsense2 for x86_64 CI out of the PyPI wheel `pyrealsense2`.
#
# Why: librealsense is not in Debian's archive, and CI cannot reach Intel's apt repository.
# The wheel's Python extension module `pyrealsense2.cpython-311-*.so` contains a complete,
# statically linked librealsense and exports the whole rs2_* C API. Its only outside needs are
# libusb-1.0, libudev and the libpython3.11 symbols of the pybind11 glue (never called by us).
#
# What realsense-sys 2.56.5 (used by realsense-rust 1.3) needs, read from its build.rs:
#   - `pkg-config realsense2` with a Version whose major number is 2; it then emits one
#     `rustc-link-lib` per `-l` in Libs and one `rustc-link-search` per `-L`;
#   - no headers: it ships bindings generated from librealsense 2.56.5 and runs bindgen only
#     with its `buildtime-bindgen` feature, which we do not enable.
# So the wheel is pinned to 2.56.5 (same C API and enum values as those bindings).
#
# Output (default target/realsense-shim):
#   lib/librealsense2.so.2.56   the module, SONAME set to that name, libpython3.11 added to
#                               its NEEDED (patchelf)
#   lib/librealsense2.so        -> librealsense2.so.2.56, what `-lrealsense2` finds
#   lib/libpython3.11.so.1.0    -> the system's libpython (satisfies the module's Py* refs;
#                               the interpreter is loaded, never initialised or called)
#   lib/pkgconfig/realsense2.pc
# Then: PKG_CONFIG_PATH=$OUT/lib/pkgconfig cargo build -p xnavd --features realsense, and run
# with LD_LIBRARY_PATH=$OUT/lib (cargo only adds link paths under target/<profile> itself).
#
# Usage: scripts/realsense-shim.sh [OUT_DIR]   (prints the PKG_CONFIG_PATH line to use last)
# Idempotent: a finished shim of the same version is kept.
set -euo pipefail
cd "$(dirname "$0")/.."

VERSION="${XNAV_PYREALSENSE2_VERSION:-2.56.5.9235}"
OUT="${1:-target/realsense-shim}"
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
LIB="$OUT/lib"
STAMP="$OUT/.done-$VERSION"

die() { echo "realsense-shim: $*" >&2; exit 1; }
# pip from the venv of scripts/setup.sh (a fresh Debian has no system pip).
. scripts/tools-env.sh

if [ "$(uname -m)" != x86_64 ]; then
    die "only x86_64 wheels carry the C API in a usable form (found $(uname -m)); on the Jetson install librealsense2-dev instead (deploy/README.md)"
fi

if [ ! -f "$STAMP" ]; then
    "$XNAV_PY" -m pip --version >/dev/null 2>&1 || die "no pip: scripts/setup.sh makes the venv $XNAV_VENV with it"

    # libpython3.11: the running python if it is 3.11 with a shared library, else Debian's.
    PYLIB=""
    if python3 -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)'; then
        d="$(python3 -c 'import sysconfig as s; print(s.get_config_var("LIBDIR") or "")')"
        if [ -e "$d/libpython3.11.so.1.0" ]; then PYLIB="$d/libpython3.11.so.1.0"; fi
    fi
    if [ -z "$PYLIB" ]; then
        for d in /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/lib; do
            if [ -e "$d/libpython3.11.so.1.0" ]; then PYLIB="$d/libpython3.11.so.1.0"; break; fi
        done
    fi
    [ -n "$PYLIB" ] || die "libpython3.11.so.1.0 not found (Debian: apt-get install libpython3.11)"
    for l in libusb-1.0.so.0 libudev.so.1; do
        # (no `grep -q` on a pipe: under pipefail its early exit fails the pipeline)
        ldconfig -p 2>/dev/null | grep -F "$l" >/dev/null || die "$l not found (Debian: apt-get install libusb-1.0-0 libudev1)"
    done

    command -v patchelf >/dev/null || die "patchelf is needed (Debian: apt-get install patchelf)"
    # Version: the C API version (major.minor.patch), as librealsense's own realsense2.pc has;
    # SOVER: major.minor, as librealsense's own SONAME librealsense2.so.2.56 has.
    API_VERSION="$(echo "$VERSION" | cut -d. -f1-3)"
    SOVER="$(echo "$VERSION" | cut -d. -f1-2)"
    WORK="$OUT/work"
    rm -rf "$WORK" "$LIB"
    mkdir -p "$WORK" "$LIB/pkgconfig"
    # The cp311 manylinux wheel whatever the local python is: we only take its .so.
    "$XNAV_PY" -m pip download --quiet --no-deps --only-binary=:all: \
        --platform manylinux1_x86_64 --python-version 3.11 --implementation cp \
        "pyrealsense2==$VERSION" -d "$WORK" ||
        die "pip could not fetch pyrealsense2==$VERSION"
    WHEEL="$(ls "$WORK"/pyrealsense2-*.whl | head -n1)"
    python3 - "$WHEEL" "$WORK" <<'EOF'
import sys, zipfile
wheel, dest = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    names = [n for n in z.namelist() if n.startswith("pyrealsense2/pyrealsense2.") and ".so" in n]
    if len(names) != 1:
        sys.exit(f"expected one pyrealsense2 extension module in {wheel}, found {names}")
    z.extract(names[0], dest)
    print("realsense-shim: extracted " + names[0], file=sys.stderr)
EOF
    MOD="$(ls "$WORK"/pyrealsense2/pyrealsense2.*.so)"
    nm -D --defined-only "$MOD" | grep ' T rs2_create_context$' >/dev/null ||
        die "$MOD does not export the rs2_* C API"
    # Rename it to what it now is, and make it say that it needs libpython: the module leaves
    # the Py* symbols to the interpreter that would import it, and the linker's --as-needed
    # drops a bare -lpython3.11 from our binary, so the dependency goes into the module itself.
    cp "$MOD" "$LIB/librealsense2.so.$SOVER"
    # (two calls: patchelf 0.14 given both options at once writes the new NEEDED as SONAME too)
    patchelf --set-soname "librealsense2.so.$SOVER" "$LIB/librealsense2.so.$SOVER"
    patchelf --add-needed libpython3.11.so.1.0 "$LIB/librealsense2.so.$SOVER"
    readelf -d "$LIB/librealsense2.so.$SOVER" | grep "soname: \[librealsense2.so.$SOVER\]" >/dev/null ||
        die "patchelf did not set the SONAME of $LIB/librealsense2.so.$SOVER"
    ln -sf "librealsense2.so.$SOVER" "$LIB/librealsense2.so"
    ln -sf "$PYLIB" "$LIB/libpython3.11.so.1.0"
    cat >"$LIB/pkgconfig/realsense2.pc" <<EOF
# Generated by scripts/realsense-shim.sh from the PyPI wheel pyrealsense2==$VERSION (CI only).
prefix=$OUT
libdir=\${prefix}/lib
includedir=\${prefix}/include

Name: realsense2
Description: Intel(R) RealSense(tm) C API, taken from the pyrealsense2 wheel (CI shim)
Version: $API_VERSION
URL: https://github.com/IntelRealSense/librealsense
Libs: -L\${libdir} -lrealsense2
Cflags: -I\${includedir}
EOF
    rm -rf "$WORK"
    rm -f "$OUT"/.done-*
    touch "$STAMP"
    echo "realsense-shim: built from pyrealsense2==$VERSION in $OUT" >&2
fi

PKG_CONFIG_PATH="$LIB/pkgconfig" pkg-config --modversion realsense2 >/dev/null ||
    die "pkg-config cannot read $LIB/pkgconfig/realsense2.pc"
echo "PKG_CONFIG_PATH=$LIB/pkgconfig"
