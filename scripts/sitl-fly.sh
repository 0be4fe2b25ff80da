#!/usr/bin/env bash
# Fly xnavd against an already running SITL autopilot, with sim-harness in external-pose
# mode as the depth camera (it follows the SITL vehicle's pose and renders the world there).
#
#   scripts/sitl-fly.sh px4|ardupilot [--seed N] [--world stones|trees] [--duration S]
#                       [--px4-build DIR] [--release|--debug]
#
# Start the SITL first (deploy/README.md, "SITL"):
#   PX4:       make px4_sitl sihsim_quadx
#   ArduPilot: build/sitl/bin/arducopter --model + --home -35.363261,149.165230,584,0 \
#                --defaults Tools/autotest/default_params/copter.parm,deploy/sitl-ardupilot.parm \
#                --serial1 udpclient:127.0.0.1:14556 --serial2 udpclient:127.0.0.1:14550
# then run this, then arm and take off (PX4: `commander takeoff` in pxh; ArduPilot: GUIDED,
# arm, takeoff 5 from the GCS on 14550). xnavd takes over in the air and flies to the
# seed's goal; the harness prints the summary (one JSON line) when the episode ends.
#
# With --px4-build (PX4's build/px4_sitl_default) the script starts PX4's extra MAVLink
# instance for the harness itself (px4-mavlink start -u 14557 -o 14556 -m onboard);
# without it, type that into pxh yourself.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

die() { echo "sitl-fly: $*" >&2; exit 2; }

[ $# -ge 1 ] || die "usage: scripts/sitl-fly.sh px4|ardupilot [--seed N] [--world stones|trees] [--duration S] [--px4-build DIR] [--release|--debug]"
AP="$1"; shift
case "$AP" in px4|ardupilot) ;; *) die "autopilot '$AP': expected px4 or ardupilot" ;; esac
SEED=0; WORLD=stones; DURATION=300; PX4_BUILD=""; PROFILE=release
while [ $# -gt 0 ]; do
    case "$1" in
        --seed) SEED="${2:?--seed needs a number}"; shift 2 ;;
        --world) WORLD="${2:?--world needs stones or trees}"; shift 2 ;;
        --duration) DURATION="${2:?--duration needs seconds}"; shift 2 ;;
        --px4-build) PX4_BUILD="${2:?--px4-build needs a directory}"; shift 2 ;;
        --release) PROFILE=release; shift ;;
        --debug) PROFILE=debug; shift ;;
        *) die "unknown argument '$1'" ;;
    esac
done
[[ "$SEED" =~ ^[0-9]+$ ]] || die "--seed '$SEED' is not a non-negative integer"
[[ "$DURATION" =~ ^[0-9]+([.][0-9]+)?$ ]] || die "--duration '$DURATION' is not a number of seconds"
case "$WORLD" in stones|trees) ;; *) die "--world '$WORLD': expected stones or trees" ;; esac

if [ "$PROFILE" = release ]; then
    nice -n 10 cargo build --release -p xnavd -p sim-harness >&2
else
    nice -n 10 cargo build -p xnavd -p sim-harness >&2
fi
BIN="${CARGO_TARGET_DIR:-$ROOT/target}/$PROFILE"

RUN="$ROOT/target/sitl-runs/$AP-seed$SEED-$(date +%Y%m%d-%H%M%S)"
mkdir -p "$RUN"

# The harness: external-pose mode on 14556, the camera to xnavd on 14800.
cat >"$RUN/fly.toml" <<TOML
episodes = 1
seed = $SEED
duration_s = $DURATION
stop_on_outcome = true
run_dir = "$RUN/harness"

[world]
kind = "$WORLD"

[link]
depth = "127.0.0.1:14800"

[external]
link = "udpin:0.0.0.0:14556"
origin_ned = [0.0, 0.0, 0.0]
autopilot_system_id = 1

[xnavd]
mode = "none"
TOML

# The seed's goal in the autopilot's local NED, for xnavd's [goal].
GOAL_JSON="$("$BIN/sim-harness" fly --config "$RUN/fly.toml" --print-goal)"
echo "$GOAL_JSON" >"$RUN/goal.json"
GOAL_NED="$(python3 -c 'import json,sys; g=json.loads(sys.stdin.readline()); print(", ".join("%.3f" % v for v in g["ned"]))' <<<"$GOAL_JSON")"
START="$(python3 -c 'import json,sys; g=json.loads(sys.stdin.readline()); print("local NED [%s], yaw %.1f deg" % (", ".join("%.1f" % v for v in g["start_local_ned"]), g["start_yaw_deg"]))' <<<"$GOAL_JSON")"

# xnavd: the shipped SITL config with the model and log paths made absolute and this goal.
BASE="$ROOT/deploy/xnavd-sitl-$AP.toml"
sed -e "s#^model = .*#model = \"$ROOT/models/xnav-actor.onnx\"#" \
    -e "s#^dir = .*#dir = \"$RUN/xnavd-log\"#" \
    -e "s#^position = .*#position = [$GOAL_NED]#" "$BASE" >"$RUN/xnavd.toml"
"$BIN/xnavd" --check-config "$RUN/xnavd.toml" >"$RUN/check-config.txt" ||
    die "xnavd refused $RUN/xnavd.toml: see above"

if [ "$AP" = px4 ]; then
    if [ -n "$PX4_BUILD" ]; then
        "$PX4_BUILD/bin/px4-mavlink" start -u 14557 -o 14556 -m onboard -r 400000 ||
            die "could not start PX4's MAVLink instance for the harness (is px4 running?)"
    else
        echo "sitl-fly: in pxh, type: mavlink start -u 14557 -o 14556 -m onboard -r 400000" >&2
    fi
fi

echo "sitl-fly: seed $SEED ($WORLD): start $START, goal local NED [$GOAL_NED]" >&2
echo "sitl-fly: run directory $RUN" >&2

"$BIN/sim-harness" fly --config "$RUN/fly.toml" >"$RUN/summary.json" 2> >(tee "$RUN/harness.err" >&2) &
HARNESS=$!
"$BIN/xnavd" --config "$RUN/xnavd.toml" 2>"$RUN/xnavd.err" &
XNAVD=$!
cleanup() {
    kill -INT "$XNAVD" 2>/dev/null || true
    wait "$XNAVD" 2>/dev/null || true
}
trap cleanup EXIT
echo "sitl-fly: harness pid $HARNESS, xnavd pid $XNAVD; now arm and take off" >&2
wait "$HARNESS" || die "the harness failed: $RUN/harness.err"
cat "$RUN/summary.json"
