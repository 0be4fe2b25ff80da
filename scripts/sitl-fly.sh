#!/usr/bin/env bash
# Fly xnavd against a SITL autopilot, with sim-harness in external-pose mode as the depth
# camera (it follows the SITL vehicle's pose and renders the world there).
#
#   scripts/sitl-fly.sh px4|ardupilot [--model FILE] [--seed N] [--world stones|trees]
#                       [--duration S] [--px4-build DIR] [--px4-start] [--takeoff]
#                       [--release|--debug]
#
# --model FILE   the policy xnavd flies (default models/xnav-actor.onnx); the world's flight
#                height (the start to take off to, and the goal's height) comes from its
#                metadata: models/xnav-trees.onnx holds 5 m, so fly it with --world trees.
# --px4-build DIR  PX4's build/px4_sitl_default, or a prebuilt copy with the same bin/ and
#                etc/ (e.g. ../shared/sitl/px4): the script starts PX4's MAVLink instance for
#                the harness itself (mavlink start -u 14557 -o 14556 -m onboard -r 400000).
# --px4-start    also start PX4 SITL with SIH (instance 0) from that directory, in the run
#                directory, and stop it at the end.
# --takeoff      PX4: take off to the start height from PX4's shell once it is ready
#                (param MIS_TAKEOFF_ALT, commander takeoff); otherwise take off yourself.
#
# Without --px4-start, start the SITL first (deploy/README.md, "SITL rehearsal"), then run
# this, then take off (PX4: pxh> commander takeoff; ArduPilot: GUIDED, arm, take off to the
# height printed, from the GCS on 14550). xnavd takes over in the air and flies to the
# seed's goal; the harness prints the summary (one JSON line) when the episode ends.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

die() { echo "sitl-fly: $*" >&2; exit 2; }

USAGE="usage: scripts/sitl-fly.sh px4|ardupilot [--model FILE] [--seed N] [--world stones|trees] [--duration S] [--px4-build DIR] [--px4-start] [--takeoff] [--release|--debug]"
[ $# -ge 1 ] || die "$USAGE"
AP="$1"; shift
case "$AP" in px4|ardupilot) ;; *) die "autopilot '$AP': expected px4 or ardupilot" ;; esac
SEED=0; WORLD=stones; DURATION=300; PX4_BUILD=""; PX4_START=0; TAKEOFF=0; PROFILE=release
MODEL="$ROOT/models/xnav-actor.onnx"
while [ $# -gt 0 ]; do
    case "$1" in
        --model) MODEL="$(realpath -m "${2:?--model needs a file}")"; shift 2 ;;
        --seed) SEED="${2:?--seed needs a number}"; shift 2 ;;
        --world) WORLD="${2:?--world needs stones or trees}"; shift 2 ;;
        --duration) DURATION="${2:?--duration needs seconds}"; shift 2 ;;
        --px4-build) PX4_BUILD="$(realpath -m "${2:?--px4-build needs a directory}")"; shift 2 ;;
        --px4-start) PX4_START=1; shift ;;
        --takeoff) TAKEOFF=1; shift ;;
        --release) PROFILE=release; shift ;;
        --debug) PROFILE=debug; shift ;;
        *) die "unknown argument '$1'; $USAGE" ;;
    esac
done
[[ "$SEED" =~ ^[0-9]+$ ]] || die "--seed '$SEED' is not a non-negative integer"
[[ "$DURATION" =~ ^[0-9]+([.][0-9]+)?$ ]] || die "--duration '$DURATION' is not a number of seconds"
case "$WORLD" in stones|trees) ;; *) die "--world '$WORLD': expected stones or trees" ;; esac
[ -f "$MODEL" ] || die "--model $MODEL: no such file"
if [ "$AP" = ardupilot ] && [ "$PX4_START$TAKEOFF" != 00 ]; then
    die "--px4-start and --takeoff are for px4; take ArduCopter off from the GCS"
fi
if [ "$PX4_START" = 1 ] && [ -z "$PX4_BUILD" ]; then
    die "--px4-start needs --px4-build DIR"
fi
if [ -n "$PX4_BUILD" ] && [ ! -x "$PX4_BUILD/bin/px4" ]; then
    die "--px4-build $PX4_BUILD: no bin/px4 there"
fi

if [ "$PROFILE" = release ]; then
    nice -n 10 cargo build --release -p xnavd -p sim-harness >&2
else
    nice -n 10 cargo build -p xnavd -p sim-harness >&2
fi
BIN="${CARGO_TARGET_DIR:-$ROOT/target}/$PROFILE"

RUN="$ROOT/target/sitl-runs/$AP-seed$SEED-$(date +%Y%m%d-%H%M%S)"
# The engagement record outlives one run, as /run/xnavd outlives a daemon restart on the
# companion: a restarted xnavd must find what the one before it did in this flight.
STATE="$ROOT/target/sitl-runs/state-$AP"
mkdir -p "$RUN" "$STATE"

PIDS=()
cleanup() {
    for ((i = ${#PIDS[@]} - 1; i >= 0; i--)); do
        kill -INT "${PIDS[i]}" 2>/dev/null || true
        wait "${PIDS[i]}" 2>/dev/null || true
    done
}
trap cleanup EXIT

# PX4's shell commands (pxh> CMD ARGS) from outside: `px4-CMD --instance 0 ARGS`, where
# px4-CMD is a symlink to px4 (made here when the copy at hand lost its aliases).
px4_cmd() {
    local cmd="$1"; shift
    local alias="$RUN/px4-bin/px4-$cmd"
    if [ ! -e "$alias" ]; then
        mkdir -p "$RUN/px4-bin"
        ln -sf "$PX4_BUILD/bin/px4" "$alias"
    fi
    (cd "$RUN" && "$alias" --instance 0 "$@")
}

if [ "$PX4_START" = 1 ]; then
    # PX4 SITL with SIH, headless, airframe 10040 (quadrotor); its rootfs in the run dir.
    # Its bin/ as symlinks, so that the start-up script finds px4-param & co. on PATH.
    mkdir -p "$RUN/px4/bin" "$RUN/px4/rootfs"
    for f in "$PX4_BUILD"/bin/*; do
        n="$(basename "$f")"
        case "$n" in
            px4) ln -sf "$(realpath "$f")" "$RUN/px4/bin/px4" ;;
            px4-*.sh) cp "$f" "$RUN/px4/bin/$n" ;;
            px4-*) ln -sf px4 "$RUN/px4/bin/$n" ;;
        esac
    done
    (cd "$RUN/px4" && PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx \
        HEADLESS=1 exec bin/px4 -d -i 0 -w "$RUN/px4/rootfs" "$PX4_BUILD/etc") \
        >"$RUN/px4.out" 2>&1 &
    PIDS+=($!)
    for _ in $(seq 200); do
        grep -q "Startup script returned successfully" "$RUN/px4.out" && break
        kill -0 "${PIDS[0]}" 2>/dev/null || die "PX4 did not start: $RUN/px4.out"
        sleep 0.1
    done
    grep -q "Startup script returned successfully" "$RUN/px4.out" || die "PX4 did not start in 20 s: $RUN/px4.out"
    echo "sitl-fly: PX4 SITL (SIH) started, output in $RUN/px4.out" >&2
fi

# The harness: external-pose mode on 14556, the camera to xnavd on 14800; the model sets
# the world's flight height.
cat >"$RUN/fly.toml" <<TOML
episodes = 1
seed = $SEED
duration_s = $DURATION
stop_on_outcome = true
run_dir = "$RUN/harness"
model = "$MODEL"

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
HEIGHT="$(python3 -c 'import json,sys; g=json.loads(sys.stdin.readline()); print("%.1f" % -g["start_local_ned"][2])' <<<"$GOAL_JSON")"

# xnavd: the shipped SITL config with the model, log and state paths made absolute and
# this goal.
BASE="$ROOT/deploy/xnavd-sitl-$AP.toml"
if grep -q "^state_dir = " "$BASE"; then
    STATE_SED=(-e "s#^state_dir = .*#state_dir = \"$STATE\"#")
else
    STATE_SED=(-e "s#^\\[handshake\\]\$#[handshake]\\nstate_dir = \"$STATE\"#")
fi
sed -e "s#^model = .*#model = \"$MODEL\"#" \
    -e "s#^dir = .*#dir = \"$RUN/xnavd-log\"#" \
    "${STATE_SED[@]}" \
    -e "s#^position = .*#position = [$GOAL_NED]#" "$BASE" >"$RUN/xnavd.toml"
grep -q "^state_dir = \"$STATE\"" "$RUN/xnavd.toml" || die "could not set handshake.state_dir in $RUN/xnavd.toml"
"$BIN/xnavd" --check-config "$RUN/xnavd.toml" >"$RUN/check-config.txt" ||
    die "xnavd refused $RUN/xnavd.toml: see above"

if [ "$AP" = px4 ]; then
    if [ -n "$PX4_BUILD" ]; then
        px4_cmd mavlink start -u 14557 -o 14556 -m onboard -r 400000 >&2 ||
            die "could not start PX4's MAVLink instance for the harness (is px4 running?)"
    else
        echo "sitl-fly: in pxh, type: mavlink start -u 14557 -o 14556 -m onboard -r 400000" >&2
    fi
fi

echo "sitl-fly: seed $SEED ($WORLD, $(basename "$MODEL")): start $START, goal local NED [$GOAL_NED]" >&2
echo "sitl-fly: take off to $HEIGHT m; run directory $RUN" >&2

"$BIN/sim-harness" fly --config "$RUN/fly.toml" >"$RUN/summary.json" 2> >(tee "$RUN/harness.err" >&2) &
HARNESS=$!
"$BIN/xnavd" --config "$RUN/xnavd.toml" 2>"$RUN/xnavd.err" &
PIDS+=($!)
echo "sitl-fly: harness pid $HARNESS, xnavd pid ${PIDS[-1]}" >&2

if [ "$TAKEOFF" = 1 ]; then
    [ -n "$PX4_BUILD" ] || die "--takeoff needs --px4-build DIR (PX4's shell)"
    px4_cmd param set MIS_TAKEOFF_ALT "$HEIGHT" >/dev/null
    # Ready once the estimator has a position (PX4 prints it; a running PX4 may have
    # printed it long ago): try the take-off until it arms.
    for _ in $(seq 60); do
        if px4_cmd commander takeoff >/dev/null 2>&1 &&
            sleep 2 && px4_cmd commander status 2>&1 | grep -q "\] Armed"; then
            echo "sitl-fly: PX4 took off (commander takeoff) to $HEIGHT m" >&2
            break
        fi
        sleep 1
    done
else
    echo "sitl-fly: now arm and take off to $HEIGHT m" >&2
fi
wait "$HARNESS" || die "the harness failed: $RUN/harness.err"
cat "$RUN/summary.json"
