#!/usr/bin/env bash
# Rebuild the committed seed corpora (fuzz/corpus/<target>/) from real inputs:
#   mavlink_rx       what sim-harness's flight-controller emulator sends (PX4 flavour, plain
#                    and signed with the test key), captured on loopback; the pymavlink
#                    frames of firmware/xnavd/tests/vectors
#   camera_datagram  sim-harness camera datagrams (212 x 120, as in HIL), captured on
#                    loopback; the shipped example input (models/examples) as a 100 x 80 frame
#   flight_log       cut from a log the real xnavd recorded in a 4 s HIL flight, and from a
#                    `sim-harness eval --record` log
#   onnx_loader      the shipped models (models/*.onnx)
#   config           the shipped configs (deploy/*.toml)
# Needs the debug build of sim-harness and xnavd (cargo build -p sim-harness -p xnavd).
# The seeds are committed: run this only when a format changes.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
harness=$root/target/debug/sim-harness

fly_cfg() { # $1 = file, $2 = extra TOML for [fc] (signing), $3 = [xnavd] section
    cat >"$1" <<EOF
episodes = 1
seed = 2
duration_s = 4.0
run_dir = "$work/hil"
[camera]
width = 212
height = 120
rate_hz = 30.0
[link]
emulator = "${4:-udpout:127.0.0.1:14650}"
depth = "${5:-127.0.0.1:14850}"
$2
[xnavd]
$3
EOF
}

capture() { # $1 = out dir, $2 = fly config: capture both streams while the harness flies
    python3 "$root/fuzz/seeds.py" capture "$1" 5 &
    local cap=$!
    sleep 0.5
    "$harness" fly --config "$2" >/dev/null 2>&1
    wait "$cap"
}

fly_cfg "$work/plain.toml" "" 'mode = "none"'
capture "$work/plain" "$work/plain.toml"
fly_cfg "$work/signed.toml" '[fc.signing]
key_hex = "0102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f20"
link_id = 3' 'mode = "none"'
capture "$work/signed" "$work/signed.toml"
fly_cfg "$work/daemon.toml" "" "mode = \"spawn\"
binary = \"$root/target/debug/xnavd\"
config = \"$root/deploy/xnavd-sim.toml\"" "udpin:127.0.0.1:14641" "127.0.0.1:14841"
"$harness" fly --config "$work/daemon.toml" >/dev/null 2>&1
mkdir -p "$work/eval"
"$harness" eval --episodes 1 --seed 3 --record "$work/eval" >/dev/null 2>&1

python3 "$root/fuzz/seeds.py" write "$work" "$root"
