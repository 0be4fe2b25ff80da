#!/usr/bin/env bash
# Install xnavd as a systemd service on the Jetson Nano (run it there, as root).
#
#   sudo deploy/install.sh --binary xnavd --model actor.onnx [--start]
#
# What it does, in order: installs the binary to $PREFIX/bin/xnavd, the unit to
# /etc/systemd/system/xnavd.service (plus a compatibility drop-in on systemd < 239, which is
# JetPack 4's systemd 237), the udev rule to /etc/udev/rules.d/99-xnav.rules, the example
# config to /etc/xnav/xnavd.toml (only if there is none: an operator's config is never
# overwritten; the new example always lands as /etc/xnav/xnavd.example.toml), the model to
# /etc/xnav/actor.onnx (with its .xnav.json sidecar if any), the README to
# $PREFIX/share/doc/xnav/; creates the system user `xnav`; checks the config with the
# installed binary; reloads udev and systemd; enables the service (starts it with --start).
#
# DESTDIR=/some/dir: stage everything under that directory instead and run nothing on the
# system (no user, no systemctl, no udevadm): each such step is printed as "would run: ...".
# That is how CI tests this script. PREFIX (default /usr/local) moves the binary and the doc.
set -euo pipefail

HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/.." && pwd)"
DESTDIR="${DESTDIR:-}"
PREFIX="${PREFIX:-/usr/local}"

BINARY=""
MODEL=""
START=0
ALLOW_TEST_MODEL=0

usage() {
    cat >&2 <<EOF
usage: $0 --binary PATH --model PATH [--start] [--allow-test-model]
  --binary PATH        the aarch64 xnavd (scripts/build-aarch64.sh prints its path)
  --model PATH         the ONNX actor to fly (installed as /etc/xnav/actor.onnx); omit to
                       keep an already installed one
  --start              also start the service now (otherwise: enabled, starts at boot)
  --allow-test-model   accept models/test-actor*.onnx (random weights: bench tests only,
                       never a flight)
env: DESTDIR (stage into a directory, run nothing), PREFIX (default /usr/local)
EOF
    exit 2
}

while [ $# -gt 0 ]; do
    case "$1" in
    --binary) BINARY="${2:?--binary needs a path}"; shift 2 ;;
    --model) MODEL="${2:?--model needs a path}"; shift 2 ;;
    --start) START=1; shift ;;
    --allow-test-model) ALLOW_TEST_MODEL=1; shift ;;
    -h | --help) usage ;;
    *) echo "install: unknown argument: $1" >&2; usage ;;
    esac
done

die() { echo "install: $*" >&2; exit 1; }
say() { echo "install: $*"; }
# Run a command on the live system, or only say it in DESTDIR mode.
run() {
    if [ -n "$DESTDIR" ]; then
        echo "would run: $*"
    else
        "$@"
    fi
}

[ -n "$BINARY" ] || { echo "install: --binary is required" >&2; usage; }
[ -f "$BINARY" ] || die "no such binary: $BINARY"
[ -f "$HERE/xnavd.service" ] || die "deploy/xnavd.service not found next to this script"
[ -f "$HERE/99-xnav.rules" ] || die "deploy/99-xnav.rules not found next to this script"
[ -f "$HERE/xnavd.example.toml" ] || die "deploy/xnavd.example.toml not found next to this script"
if [ -n "$MODEL" ]; then
    [ -f "$MODEL" ] || die "no such model: $MODEL"
    case "$(basename "$MODEL")" in
    test-actor*)
        [ "$ALLOW_TEST_MODEL" = 1 ] ||
            die "$MODEL is the random-weight test model: it must not fly (--allow-test-model for a bench test)"
        ;;
    esac
fi

if [ -z "$DESTDIR" ]; then
    [ "$(id -u)" = 0 ] || die "run as root (sudo), or set DESTDIR to stage into a directory"
    command -v systemctl >/dev/null || die "systemctl not found: this installs a systemd service"
    # The binary must be for this machine (an x86_64 build on the Jetson fails only at start).
    want="$(uname -m)"
    have="$( (readelf -h "$BINARY" 2>/dev/null || true) | sed -n 's/^ *Machine: *//p')"
    case "$want:$have" in
    aarch64:AArch64 | x86_64:*X86-64 | *:) ;;
    *) die "$BINARY is built for '$have', this machine is $want (scripts/build-aarch64.sh builds for the Jetson)" ;;
    esac
fi

D="$DESTDIR"
BIN_DST="$PREFIX/bin/xnavd"
UNIT_DST="/etc/systemd/system/xnavd.service"

say "binary -> $D$BIN_DST"
install -D -m 0755 "$BINARY" "$D$BIN_DST"

say "unit -> $D$UNIT_DST"
install -d -m 0755 "$D/etc/systemd/system"
# The unit names /usr/local/bin/xnavd; follow PREFIX.
sed "s#/usr/local/bin/xnavd#$BIN_DST#g; s#/usr/local/share/doc/xnav#$PREFIX/share/doc/xnav#g" \
    "$HERE/xnavd.service" >"$D$UNIT_DST"
chmod 0644 "$D$UNIT_DST"

# systemd < 239 (Ubuntu 18.04 / JetPack 4 has 237) does not know the @system-service group: an
# allow-list made of an unknown group would be empty, so xnavd could not even open a file.
# There, replace the filter by a deny-list of groups that 237 knows (same groups that
# `systemd-analyze security` checks).
SYSTEMD_VERSION="${XNAV_SYSTEMD_VERSION:-}"
if [ -z "$SYSTEMD_VERSION" ] && command -v systemctl >/dev/null; then
    SYSTEMD_VERSION="$(systemctl --version 2>/dev/null | awk 'NR == 1 {print $2}')"
fi
DROPIN_DIR="/etc/systemd/system/xnavd.service.d"
if [[ "$SYSTEMD_VERSION" =~ ^[0-9]+$ ]] && [ "$SYSTEMD_VERSION" -lt 239 ]; then
    say "systemd $SYSTEMD_VERSION < 239: drop-in $D$DROPIN_DIR/10-systemd-pre239.conf"
    install -d -m 0755 "$D$DROPIN_DIR"
    cat >"$D$DROPIN_DIR/10-systemd-pre239.conf" <<'EOF'
# Written by deploy/install.sh: this systemd predates the @system-service group (v239).
[Service]
SystemCallFilter=
SystemCallFilter=~@clock @cpu-emulation @debug @module @mount @obsolete @privileged @raw-io @reboot @resources @swap
EOF
else
    rm -f "$D$DROPIN_DIR/10-systemd-pre239.conf"
fi

say "udev rule -> $D/etc/udev/rules.d/99-xnav.rules"
install -D -m 0644 "$HERE/99-xnav.rules" "$D/etc/udev/rules.d/99-xnav.rules"

say "config -> $D/etc/xnav/"
install -d -m 0750 "$D/etc/xnav"
install -m 0640 "$HERE/xnavd.example.toml" "$D/etc/xnav/xnavd.example.toml"
if [ -e "$D/etc/xnav/xnavd.toml" ]; then
    say "keeping the existing /etc/xnav/xnavd.toml (compare with xnavd.example.toml)"
else
    install -m 0640 "$HERE/xnavd.example.toml" "$D/etc/xnav/xnavd.toml"
fi

if [ -n "$MODEL" ]; then
    say "model -> $D/etc/xnav/actor.onnx"
    install -m 0640 "$MODEL" "$D/etc/xnav/actor.onnx"
    rm -f "$D/etc/xnav/actor.xnav.json" "$D/etc/xnav/actor.onnx.xnav.json"
    for sidecar in "${MODEL%.onnx}.xnav.json" "$MODEL.xnav.json"; do
        if [ -f "$sidecar" ]; then
            say "model metadata -> $D/etc/xnav/actor.onnx.xnav.json"
            install -m 0640 "$sidecar" "$D/etc/xnav/actor.onnx.xnav.json"
            break
        fi
    done
elif [ ! -e "$D/etc/xnav/actor.onnx" ]; then
    say "WARNING: no model installed yet: copy the actor to /etc/xnav/actor.onnx (or rerun with --model)"
fi

for doc in "$HERE/README.md"; do
    [ -f "$doc" ] && install -D -m 0644 "$doc" "$D$PREFIX/share/doc/xnav/$(basename "$doc")"
done

# The service user: no login, no home of its own; device access comes from the unit's
# SupplementaryGroups, so those groups must exist.
for g in dialout plugdev video; do
    if [ -n "$DESTDIR" ]; then
        echo "would run: groupadd --system $g   (if missing)"
    elif ! getent group "$g" >/dev/null; then
        groupadd --system "$g"
    fi
done
if [ -n "$DESTDIR" ]; then
    echo "would run: useradd --system --user-group --no-create-home --home-dir /var/lib/xnav --shell /usr/sbin/nologin xnav   (if missing)"
elif ! getent passwd xnav >/dev/null; then
    useradd --system --user-group --no-create-home --home-dir /var/lib/xnav \
        --shell /usr/sbin/nologin --comment "xnav navigation daemon" xnav
fi
# Config and model readable by the service (group xnav), writable by root only.
run chown -R root:xnav /etc/xnav
run chmod 0750 /etc/xnav
# The MAVLink signing key is the exception: xnavd refuses a key the group or others may
# read, so it must be the service user's own, mode 0600 (root:xnav 0600 would leave xnavd
# unable to read it; root:xnav 0640 would be refused). Every key_file the config names,
# and /etc/xnav/*.key.
keys="$(sed -n 's/^[[:space:]]*key_file[[:space:]]*=[[:space:]]*"\([^"]*\)".*/\1/p' "$D/etc/xnav/xnavd.toml" 2>/dev/null)"
for k in $keys "$D"/etc/xnav/*.key; do
    k="${k#"$D"}"
    [ -n "$k" ] || continue
    if [ ! -e "$D$k" ]; then
        continue
    elif [ -n "$DESTDIR" ]; then
        echo "would run: chown xnav:xnav $k; chmod 0600 $k"
    else
        chown xnav:xnav "$k"
        chmod 0600 "$k"
    fi
done

# The installed binary must accept the installed config before the service is enabled.
if [ -n "$DESTDIR" ]; then
    echo "would run: runuser -u xnav -- $BIN_DST --check-config /etc/xnav/xnavd.toml"
else
    # As the service user, so that a file it cannot read fails here and not at take-off.
    runuser -u xnav -- "$BIN_DST" --check-config /etc/xnav/xnavd.toml ||
        die "/etc/xnav/xnavd.toml does not pass xnavd --check-config: fix it, then rerun"
fi

run udevadm control --reload-rules
run udevadm trigger --subsystem-match=usb --subsystem-match=tty --subsystem-match=video4linux
run systemctl daemon-reload
run systemctl enable xnavd.service
if [ "$START" = 1 ]; then
    run systemctl restart xnavd.service
    say "started: journalctl -u xnavd -f"
else
    say "enabled (starts at boot): systemctl start xnavd; journalctl -u xnavd -f"
fi
