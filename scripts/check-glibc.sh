#!/usr/bin/env bash
# Fail if BINARY needs a glibc newer than MAX (default 2.27, JetPack 4 = Ubuntu 18.04).
#
# Why: a binary that references one GLIBC_2.28+ symbol version does not start on the Jetson
# ("version `GLIBC_2.28' not found"), and nothing on the build machine shows it. Debian's
# aarch64 gcc links against glibc 2.36 and produces exactly such binaries; cargo-zigbuild
# with the `.2.27` target suffix does not. This script is the gate between the two.
#
# It reads the dynamic symbol table (`objdump -T`: every undefined symbol with its version)
# and the version-needs section (`objdump -p`), takes the highest GLIBC_x.y of either, and
# names the symbols that are too new. The same check applies to GLIBCXX_ (libstdc++, only
# present when the RealSense backend is linked in): Ubuntu 18.04's libstdc++ (gcc 8) stops at
# GLIBCXX_3.4.25, override with MAX_GLIBCXX.
#
# Usage: scripts/check-glibc.sh BINARY [MAX]      exit 0 ok, 1 too new, 2 cannot check
set -euo pipefail

usage() { echo "usage: $0 BINARY [MAX_GLIBC_VERSION]   (e.g. $0 target/cross/aarch64-unknown-linux-gnu/deploy/xnavd 2.27)" >&2; exit 2; }
[ $# -ge 1 ] && [ $# -le 2 ] || usage
BIN="$1"
MAX="${2:-2.27}"
MAX_GLIBCXX="${MAX_GLIBCXX:-3.4.25}"
[[ "$MAX" =~ ^[0-9]+\.[0-9]+(\.[0-9]+)?$ ]] || { echo "check-glibc: MAX must look like 2.27, got '$MAX'" >&2; exit 2; }
[ -f "$BIN" ] || { echo "check-glibc: no such file: $BIN" >&2; exit 2; }

# An objdump that reads this binary's architecture: the cross one, the multiarch one, or LLVM's.
OBJDUMP=""
for t in aarch64-linux-gnu-objdump objdump llvm-objdump; do
    if command -v "$t" >/dev/null && "$t" -p "$BIN" >/dev/null 2>&1 &&
        ! "$t" -p "$BIN" 2>&1 | grep -q "file format not recognized"; then
        OBJDUMP="$t"
        break
    fi
done
[ -n "$OBJDUMP" ] || {
    echo "check-glibc: no objdump reads $BIN (Debian: apt-get install binutils-aarch64-linux-gnu, or llvm)" >&2
    exit 2
}

SYMS="$("$OBJDUMP" -T "$BIN" 2>/dev/null || true)"
NEEDS="$("$OBJDUMP" -p "$BIN" 2>/dev/null || true)"
if [ -z "$SYMS" ] || ! grep -q "DYNAMIC SYMBOL TABLE" <<<"$SYMS"; then
    # A static binary has no dynamic symbols and so no glibc version needs at all.
    if grep -q "NEEDED" <<<"$NEEDS"; then
        echo "check-glibc: $OBJDUMP -T printed no dynamic symbol table for a dynamic binary: $BIN" >&2
        exit 2
    fi
    echo "check-glibc: OK: $BIN is static (no glibc symbol versions needed)"
    exit 0
fi

# version_gt A B: A > B in version order.
version_gt() { [ "$1" != "$2" ] && [ "$(printf '%s\n%s\n' "$1" "$2" | sort -V | tail -n1)" = "$1" ]; }

fail=0
check_family() { # PREFIX LIMIT
    local prefix="$1" limit="$2" versions highest v
    versions="$( { grep -o "${prefix}_[0-9][0-9.]*" <<<"$SYMS" || true; grep -o "${prefix}_[0-9][0-9.]*" <<<"$NEEDS" || true; } |
        sed "s/^${prefix}_//; s/\.$//" | sort -uV)"
    if [ -z "$versions" ]; then
        echo "check-glibc: $prefix: none needed"
        return
    fi
    highest="$(tail -n1 <<<"$versions")"
    echo "check-glibc: $prefix versions needed: $(tr '\n' ' ' <<<"$versions")(highest $highest, limit $limit)"
    for v in $versions; do
        if version_gt "$v" "$limit"; then
            fail=1
            echo "check-glibc: FAIL: needs ${prefix}_$v > ${prefix}_$limit, from:" >&2
            grep "(${prefix}_$v)\|[[:space:]]${prefix}_$v[[:space:]]" <<<"$SYMS" | awk '{print "    " $NF}' | sort -u | head -n 20 >&2
        fi
    done
}

MACHINE="$( (readelf -h "$BIN" 2>/dev/null || true) | sed -n 's/^ *Machine: *//p')"
echo "check-glibc: $BIN (${MACHINE:-unknown machine}, read with $OBJDUMP)"
check_family GLIBC "$MAX"
check_family GLIBCXX "$MAX_GLIBCXX"
if [ "$fail" = 0 ]; then
    echo "check-glibc: OK: $BIN starts on glibc $MAX"
else
    echo "check-glibc: $BIN would not start on glibc $MAX (build it with scripts/build-aarch64.sh: cargo zigbuild --target aarch64-unknown-linux-gnu.$MAX)" >&2
fi
exit "$fail"
