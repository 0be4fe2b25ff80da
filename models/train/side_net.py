#!/usr/bin/env python3
"""The paper's network built to tell the image halves apart, its few gains tuned by CEM.

Why: the actor's CNN ends in a global average pool, so its eight features say *how much*
of the image is near, never *where*: a trunk on the left and the same trunk on the right
give the same features, and the head cannot choose the side to pass on. Every student of a
side-choosing teacher stalled on that (``SEEING.md``). A fixed input gain of -1 on the left
half and +1 on the right (``actor.signed_halves_gain``, exported as ``Mul`` in front of the
first conv) lets a conv channel with weight +1 see only the right half's near content and
one with weight -1 only the left half's. The network is otherwise the paper's: the same
three conv blocks, pools, GAP and 14-64-32 head.

The weights are structured, not random: conv1 channel ``k`` is ``relu(+-x - theta_k)``
with four thresholds per side, conv2 and conv3 pass their channel on, and the head computes

    yaw     = tanh(avoid * (L - R) + goal * (xi - 0.5))        (L, R: left/right nearness)
    forward = tanh(f0 + f1 * relu(1 - brake * (L + R)))
    v_z     = tanh(climb * (hold - desc relu(r0 - d_xy) - d_z) + lift * n)   (3 actions only)

(3 actions: the yaw also gets ``tie * n``, with ``n = 1 - relu(1 - brake (L + R))`` the
near content of both halves, a turn that breaks the tie when a wide rock fills both.)

so it turns away from the half with more near content, toward the goal otherwise, and
slows for near content. A 3-action model holds ``hold_dz`` above the goal's height and its
gain is zero from row ``cut`` down, so it sees only what reaches above about its flight
height: lower rocks pass under it, taller ones are flown around. With ``--band`` (the
shipped stones model) those rows are not zeroed but form the lower band (``BAND`` below):
two channels see it alone, and the head slows and climbs for a rock rising from the ground
there. ``search`` tunes the gains by the cross-entropy method in the harness (Gymnasium env,
this very network in torch); ``export`` writes the ONNX file with metadata. Seeds: training ``--seed0`` (default 8 100 000 + 1000 k per iteration), selection
8 200 000..8 200 099; the report seeds 100000..100099 are never used here.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
import actor as A  # noqa: E402

#: name, start, low, high
PARAMS = [
    ("theta", 0.25, 0.0, 0.8),   # nearness threshold of the first channel (1 - d / 10 m)
    ("delta", 0.1, 0.0, 0.2),    # step between the four thresholds of a side
    ("avoid", 25.0, 0.0, 200.0),
    ("goal", 2.5, 0.2, 8.0),
    ("brake", 1.7, 0.0, 30.0),
    ("f0", -2.0, -4.0, 0.0),
    ("f1", 2.4, 0.0, 6.0),
]
#: 3-action models: the vertical-speed gain, the height held above the goal's (m), and the
#: first image row the gain zeroes (the ground and anything below the flight height sits
#: under the horizon; what is taller than the flight height reaches above it).
CLIMB = [("climb", 8.0, 0.0, 40.0), ("hold_dz", 1.2, 0.0, 2.0), ("cut", 46.0, 30.0, 80.0),
         ("tie", 0.0, -2.0, 2.0),   # turn (+ right) for near content seen equally on both sides
         ("lift", 0.0, 0.0, 3.0),   # climb for near content
         ("desc", 0.0, 0.0, 3.0),   # lower the held height by desc * relu(r0 - d_xy) near the goal
         ("r0", 0.0, 0.0, 0.3)]     # (both in network units: d_xy / 70 m)
#: The lower band (3-action models, optional): rows from ``cut`` down carry a gain that
#: alternates sign like a checkerboard and scales each row by ``1 / (n_ground + lb_m)``,
#: with ``n_ground`` the nearness of the empty ground there seen from the held height. The
#: upper-band channels average row pairs, where the alternation cancels the lower band (and
#: what is left of it falls on both halves alike); two channels take half the difference of
#: a row pair instead and see only the lower band,
#: normalised so that the ground sits under 1 and a rock rising from it above. The head
#: climbs (``lift_lb``) and slows (``brake_lb``) for what that band sees.
BAND = [("lb_m", 0.2, 0.02, 0.8), ("lb_theta", 1.1, 0.5, 2.5), ("lift_lb", 1.0, 0.0, 4.0),
        ("brake_lb", 0.5, 0.0, 6.0)]
#: Not searched (set by hand in the shipped stones file): ``goal_far``, a turn towards a goal
#: more than 90 degrees off the nose over what the sides see (band models only).
SELECT_SEED0 = 8_200_000


def space(actions: int, band: bool = False) -> list:
    return PARAMS + (CLIMB if actions == 3 else []) + (BAND if band and actions == 3 else [])


def ground_nearness(flight_height_m: float) -> np.ndarray:
    """Nearness of the empty ground per image row seen from ``flight_height_m`` [80]: the
    reference image's rows."""
    sys.path.insert(0, str(HERE))
    import export_actor as E

    return np.asarray(E.reference_depth("stones", flight_height_m)).mean(axis=1)


_GROUND: dict = {}


def build(p: dict, actions: int) -> A.Actor:
    """The structured actor for gains ``p`` (see the module doc)."""
    gain = A.signed_halves_gain()
    band = "lb_m" in p
    cut = int(round(p["cut"])) if "cut" in p else None
    if cut is not None:
        gain[cut:, :] = 0.0
    if band:
        h = round(2.0 + p["hold_dz"], 3)  # the held height, to the millimetre
        if h not in _GROUND:
            _GROUND[h] = ground_nearness(h)
        checker = torch.tensor([(-1.0) ** c for c in range(A.DEPTH_W)])
        for r in range(cut, A.DEPTH_H):
            gain[r, :] = checker * (-1.0) ** (r - cut) / (float(_GROUND[h][r]) + p["lb_m"])
    net = A.Actor(actions, gain)
    c = A.CNN_FEATURES
    # Band models: three thresholds per side in channels 0-2 (right) and 4-6 (left), each
    # the mean of a row pair; channels 3 and 7 the lower band.
    upper = 3 if band else 4
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, (torch.nn.Conv2d, torch.nn.Linear)):
                m.weight.zero_()
                m.bias.zero_()
        b1 = net.cnn.block1.conv
        for k in range(upper):
            th = p["theta"] + k * p["delta"]
            if band:
                b1.weight[k, 0, 1:3, 1] = 0.5       # right half (gain +1), a row pair
                b1.weight[4 + k, 0, 1:3, 1] = -0.5  # left half (gain -1)
            else:
                b1.weight[k, 0, 1, 1] = 1.0       # right half (gain +1)
                b1.weight[4 + k, 0, 1, 1] = -1.0  # left half (gain -1)
            b1.bias[k] = -th
            b1.bias[4 + k] = -th
        if band:
            for ch, th in ((3, p["lb_theta"]), (7, p["lb_theta"] + 0.3)):
                b1.weight[ch, 0, 1, 1], b1.weight[ch, 0, 2, 1] = 0.5, -0.5
                b1.bias[ch] = -th
        for blk in (net.cnn.block2, net.cnn.block3):
            for ch in range(c):
                blk.conv.weight[ch, ch, 1, 1] = 1.0
        h = net.head
        xi, dz = c + 2, c + 1
        # fc1 units: 0 relu(L-R), 1 relu(R-L), 2 relu(1 - brake (L+R)), 3 relu(xi-.5),
        # 4 relu(.5-xi), 5 relu(.5-dz), 6 relu(dz-.5)
        for k in range(upper):
            h.fc1.weight[0, 4 + k], h.fc1.weight[0, k] = 0.25, -0.25
            h.fc1.weight[1, 4 + k], h.fc1.weight[1, k] = -0.25, 0.25
            h.fc1.weight[2, 4 + k] = h.fc1.weight[2, k] = -0.25 * p["brake"]
        h.fc1.bias[2] = 1.0
        h.fc1.weight[3, xi], h.fc1.bias[3] = 1.0, -0.5
        h.fc1.weight[4, xi], h.fc1.bias[4] = -1.0, 0.5
        target = 0.5 + p.get("hold_dz", 0.0) / A.STATE_SCALE["d_z_span"]
        h.fc1.weight[5, dz], h.fc1.bias[5] = -1.0, target
        h.fc1.weight[6, dz], h.fc1.bias[6] = 1.0, -target
        if actions == 3:
            # unit 7: nearness of the goal, for the descent (3 actions only).
            h.fc1.weight[7, c], h.fc1.bias[7] = -1.0, p.get("r0", 0.0)
        if band:
            # unit 8: the lower band's near content; it also brakes (unit 2).
            h.fc1.weight[8, 3] = h.fc1.weight[8, 7] = 0.5
            h.fc1.weight[2, 3] = h.fc1.weight[2, 7] = -0.5 * p["brake_lb"]
            # units 9, 10: the goal more than 90 degrees off the nose, right and left.
            h.fc1.weight[9, xi], h.fc1.bias[9] = 1.0, -0.75
            h.fc1.weight[10, xi], h.fc1.bias[10] = -1.0, 0.25
        for u in range(11 if band else 7):
            h.fc2.weight[u, u] = 1.0
        # Held height, lowered near the goal: fc2 units 5 and 6 are relu(+-(target -
        # desc * relu(r0 - d_xy) - d_z)); with desc = 0 they are fc1's units 5 and 6.
        if actions == 3:
            d = p.get("desc", 0.0)
            h.fc2.weight[5].zero_()
            h.fc2.weight[6].zero_()
            h.fc2.weight[5, 5], h.fc2.weight[5, 6], h.fc2.weight[5, 7] = 1.0, -1.0, -d
            h.fc2.weight[6, 5], h.fc2.weight[6, 6], h.fc2.weight[6, 7] = -1.0, 1.0, d
        yaw = actions - 1
        h.fc3.weight[yaw, 0], h.fc3.weight[yaw, 1] = p["avoid"], -p["avoid"]
        h.fc3.weight[yaw, 3], h.fc3.weight[yaw, 4] = p["goal"], -p["goal"]
        h.fc3.weight[0, 2], h.fc3.bias[0] = p["f1"], p["f0"]
        if actions == 3:
            h.fc3.weight[1, 5], h.fc3.weight[1, 6] = p["climb"], -p["climb"]
            # 1 - unit 2 grows with the near content of both halves.
            tie, lift = p.get("tie", 0.0), p.get("lift", 0.0)
            h.fc3.weight[yaw, 2] -= tie
            h.fc3.bias[yaw] += tie
            h.fc3.weight[1, 2] -= lift
            h.fc3.bias[1] += lift
            if band:
                h.fc3.weight[1, 8] = p["lift_lb"]
                # A goal behind turns harder (``goal_far``), over what the sides see.
                gf = p.get("goal_far", 0.0)
                h.fc3.weight[yaw, 9], h.fc3.weight[yaw, 10] = gf, -gf
    return net.eval()


_ENV = None


def _env(task: dict):
    global _ENV
    if _ENV is None or _ENV[0] != task:
        import gymnasium as gym
        import xnav_gym  # noqa: F401

        torch.set_num_threads(1)
        kw = {"actions": "height_hold"} if task["actions"] == 2 else {"ceiling": task.get("ceiling")}
        kw = {k: v for k, v in kw.items() if v is not None}
        env = gym.make(task["env_id"], **kw).unwrapped
        _ENV = (task, env)
    return _ENV[1]


def fly(job) -> dict:
    """Fly gains ``p`` on ``seeds``: counts of outcomes."""
    task, p, seeds = job
    env = _env(task)
    net = build(p, task["actions"])
    out = {"success": 0, "crash": 0, "timeout": 0, "out_of_area": 0}
    with torch.no_grad():
        for s in seeds:
            obs, _ = env.reset(seed=int(s))
            done, info = False, {}
            while not done:
                a = net(torch.from_numpy(obs["depth"][None]), torch.from_numpy(obs["state"][None]))[0]
                obs, _, te, tr, info = env.step(a.numpy())
                done = te or tr
            o = info.get("outcome") or "timeout"
            out[o] = out.get(o, 0) + 1
    return out


def score(o: dict, crash_weight: float = 2.0) -> float:
    return o.get("success", 0) - crash_weight * (o.get("crash", 0) + o.get("out_of_area", 0))


def search(a: argparse.Namespace) -> None:
    sp = space(a.actions, a.band)
    names = [s[0] for s in sp]
    lo, hi = np.array([s[2] for s in sp]), np.array([s[3] for s in sp])
    mu = np.array([s[1] for s in sp])
    if a.start:
        st = json.loads(Path(a.start).read_text())["params"]
        mu = np.array([st.get(n, d) for n, d in zip(names, mu)])
    sd = a.sd_scale * (hi - lo)
    rng = np.random.default_rng(a.seed)
    task = {"env_id": a.env_id, "actions": a.actions, "ceiling": a.ceiling}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    log = open(out / "log.txt", "a")
    print(f"start {' '.join(sys.argv)}", file=log, flush=True)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", str(HERE)], capture_output=True, text=True,
                           cwd=HERE).stdout.strip()
    print(f"commit {commit}{'-dirty' if dirty else ''}", file=log, flush=True)
    best = None
    with mp.Pool(a.procs) as pool:
        for it in range(a.iters):
            seeds = np.arange(a.seed0 + 1000 * it, a.seed0 + 1000 * it + a.episodes)
            P = np.clip(mu + sd * rng.standard_normal((a.pop, len(mu))), lo, hi)
            P[0] = mu
            res = pool.map(fly, [(task, dict(zip(names, map(float, x))), seeds) for x in P])
            sc = np.array([score(r, a.crash_weight) for r in res])
            el = np.argsort(-sc)[: a.elite]
            mu = P[el].mean(0)
            sd = np.maximum(P[el].std(0), 0.02 * (hi - lo))
            sel = pool.map(fly, [(task, dict(zip(names, map(float, mu))), s)
                                 for s in np.array_split(np.arange(SELECT_SEED0, SELECT_SEED0 + a.select), a.procs)])
            tot = {k: sum(r.get(k, 0) for r in sel) for k in sel[0]}
            row = {"iter": it, "train_best": res[el[0]], "train_mean_score": float(sc.mean()),
                   "selection": tot, "params": dict(zip(names, map(float, mu)))}
            print(json.dumps(row), file=log, flush=True)
            print(f"iter {it}: train best {res[el[0]]} selection {tot}", flush=True)
            if best is None or score(tot, a.crash_weight) >= score(best["selection"], a.crash_weight):  # ties: the later, more refined mean
                best = row
                (out / "best.json").write_text(json.dumps(best, indent=1))


def export(a: argparse.Namespace) -> None:
    sys.path.insert(0, str(HERE))
    import export_actor as E

    row = json.loads(Path(a.params).read_text())
    net = build(row["params"], a.actions)
    # A 3-action model's explanation baseline is cruising at its hold height over empty
    # ground: the reference state's d_z is the held one and the reference image is the
    # ground seen from there, so the explanation asks what differs from cruising.
    ref_state, flight_h = None, a.flight_height
    if a.actions == 3:
        hold = row["params"]["hold_dz"]
        ref_state = list(A.REFERENCE_STATE)
        ref_state[1] = 0.5 + hold / A.STATE_SCALE["d_z_span"]
        flight_h = (a.flight_height if a.flight_height is not None else 2.0) + hold
    pt = Path(a.params).with_suffix(".pt")
    torch.save(net.state_dict(), pt)
    info = E.export(pt, Path(a.onnx), world=a.world, run_dir=Path(a.params).parent,
                    training_commit=a.training_commit,
                    flight_height_m=flight_h, hold_height_m=a.hold_height, reference_state=ref_state,
                    trainer="models/train/side_net.py: the paper's network with a signed-halves "
                            "depth gain, structured weights, gains tuned by CEM in the harness",
                    extra={"gains": row["params"], "selection": row.get("selection"),
                           "depth_gain": "-1 on columns 0..49, +1 on 50..99 (Mul before conv 1)"})
    print(json.dumps(info))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("search")
    s.add_argument("--env-id", default="xnav/Trees-v0")
    s.add_argument("--actions", type=int, default=2, choices=(2, 3))
    s.add_argument("--ceiling", type=float, default=None)
    s.add_argument("--iters", type=int, default=10)
    s.add_argument("--pop", type=int, default=16)
    s.add_argument("--elite", type=int, default=4)
    s.add_argument("--episodes", type=int, default=24)
    s.add_argument("--select", type=int, default=40)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--seed0", type=int, default=8_100_000)
    s.add_argument("--procs", type=int, default=2)
    s.add_argument("--start", default=None, help="a best.json to start the mean from")
    s.add_argument("--sd-scale", type=float, default=0.15, help="initial spread, share of each range")
    s.add_argument("--crash-weight", type=float, default=2.0, help="score = successes - w * (crashes + out of area)")
    s.add_argument("--band", action="store_true", help="3 actions: search the lower-band gains too")
    s.add_argument("--out", required=True)
    e = sub.add_parser("export")
    e.add_argument("--params", required=True)
    e.add_argument("--onnx", required=True)
    e.add_argument("--actions", type=int, default=2, choices=(2, 3))
    e.add_argument("--world", default="trees")
    e.add_argument("--flight-height", type=float, default=None)
    e.add_argument("--hold-height", type=float, default=None)
    e.add_argument("--training-commit", default=None,
                   help="the commit holding side_net.py as the search ran (default: its log's)")
    a = ap.parse_args()
    search(a) if a.cmd == "search" else export(a)


if __name__ == "__main__":
    main()
