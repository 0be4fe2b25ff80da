#!/usr/bin/env python3
"""A teacher the paper's network can copy exactly, tuned in the harness by CMA-ES.

The actor ends its CNN in a global average pool: the head sees *how much* of the image is
near, not *where* (3 convs of 3x3 with 2x2 pools: a receptive field of 18 pixels, so
position only within that of the zero-padded border). A teacher that uses ray casts ahead
of the vehicle (``navlib.LateralExpert``) asks the student for position information it
cannot have; its students stayed far below it. This teacher decides from what the GAP
network can compute itself:

* ``a_k``: the share of depth pixels nearer than ``D_k`` (``D = 2, 3, 4.5, 6.5`` m) -- one
  ReLU threshold per channel in the first conv, passed through the pools, averaged;
* the six state features (distance and bearing to the goal, speeds, measured yaw rate).

Rule (all parameters tuned): ``danger = sum_k w_k a_k`` governs the speed, ``threat =
sum_k t_k a_k`` the turn (the vehicle needs ~2 m to brake from 3.5 m/s, so the speed must
answer to farther things than the turn); the forward speed falls with
``danger`` (to a creep speed at ``danger >= brake``, to a standstill at ``danger >= stop``)
and with the goal bearing; the yaw rate
blends the goal turn with a full-rate avoidance turn by ``clip(threat / turn, 0, 1)``; the
avoidance side is the way the vehicle already turns (the measured yaw rate, a state input)
when that exceeds ``commit`` of the limit, else the goal side when the goal is more than
``side_deg`` off the nose, else right.

``search`` tunes the parameters with CMA-ES on training seeds (``--seed0``, default
4 000 000 + k) and writes the best to JSON; ``probe`` flies a parameter file on other seeds.
The report seeds 100000..100099 are never used here.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

import navlib as N

THRESH_M = (2.0, 3.0, 4.5, 6.5)
DEPTH_MAX_M = 10.0
#: nearness threshold per distance: nearness = 1 - d / d_max
THRESH_NEAR = np.array([1.0 - d / DEPTH_MAX_M for d in THRESH_M], dtype=np.float32)

#: name, initial value, low, high
PARAMS = [
    ("w0", 30.0, 0.0, 100.0),
    ("w1", 20.0, 0.0, 100.0),
    ("w2", 10.0, 0.0, 100.0),
    ("w3", 5.0, 0.0, 100.0),
    ("t0", 30.0, 0.0, 100.0),
    ("t1", 20.0, 0.0, 100.0),
    ("t2", 5.0, 0.0, 100.0),
    ("t3", 0.0, 0.0, 100.0),
    ("brake", 1.0, 0.05, 5.0),
    ("turn", 0.4, 0.02, 5.0),
    ("v_min", 0.6, 0.0, 2.0),
    ("stop", 2.0, 0.1, 10.0),
    ("goal_gain", 1.5, 0.2, 4.0),
    ("goal_frac", 0.6, 0.1, 1.0),
    ("goal_v_span", 2.0, 0.5, 4.0),
    ("commit", 0.3, 0.05, 0.95),
    ("side_deg", 10.0, 0.0, 90.0),
    ("v_max", 3.5, 1.5, 4.0),
]
#: 3 actions only: height above the goal's when clear / when avoiding (m), climb gain
PARAMS_3 = [
    ("cruise", 1.2, 0.0, 1.7),
    ("climb", 1.6, 0.0, 1.7),
    ("vz_gain", 1.5, 0.3, 3.0),
]
DEFAULTS = {name: v for name, v, _, _ in PARAMS + PARAMS_3}


def pool2(x: np.ndarray) -> np.ndarray:
    """MaxPool2d(2, 2, ceil_mode=True) of a non-negative [C, H, W] array."""
    c, h, w = x.shape
    hp, wp = (h + 1) // 2 * 2, (w + 1) // 2 * 2
    if (hp, wp) != (h, w):
        x = np.pad(x, ((0, 0), (0, hp - h), (0, wp - w)))
    return x.reshape(c, hp // 2, 2, wp // 2, 2).max(axis=(2, 4))


def area_features(depth: np.ndarray) -> np.ndarray:
    """What the actor's CNN computes when its first conv thresholds the nearness per channel
    (``relu((x - t_k) / (1 - t_k))``, one channel per THRESH_M) and the next two convs pass
    those channels through: three 2x2 max-pools, then the global average. So each feature is
    the (pool-dilated) soft share of the image nearer than ``D_k``, exactly representable by
    the student (``init_cnn`` builds those weights)."""
    x = depth.reshape(1, 80, 100)
    t = THRESH_NEAR[:, None, None]
    y = np.maximum(0.0, (x - t) / (1.0 - t))
    for _ in range(3):
        y = pool2(y)
    return y.mean(axis=(1, 2)).astype(np.float32)


def init_cnn(actor) -> None:
    """Set the actor's CNN to compute :func:`area_features` in channels 0..3 (channels 4..7
    start at zero, free to learn). The head is left as it is."""
    import torch

    convs = [m.conv for m in actor.modules() if m.__class__.__name__ == "ConvBlock"]
    assert len(convs) == 3, "expected the paper's three conv blocks"
    with torch.no_grad():
        for i, conv in enumerate(convs):
            conv.weight.zero_()
            conv.bias.zero_()
            for k, t in enumerate(THRESH_NEAR.tolist()):
                if i == 0:
                    conv.weight[k, 0, 1, 1] = 1.0 / (1.0 - t)
                    conv.bias[k] = -t / (1.0 - t)
                else:
                    conv.weight[k, k, 1, 1] = 1.0


class GapExpert:
    """The tuned rule above; needs only the observation (no pose, no ray casts)."""

    def __init__(self, actions: int, p: dict):
        self.actions = actions
        self.p = {**DEFAULTS, **p}

    def reset(self) -> None:
        pass

    def __call__(self, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
        p = self.p
        a = area_features(depth)
        danger = float(p["w0"] * a[0] + p["w1"] * a[1] + p["w2"] * a[2] + p["w3"] * a[3])
        threat = float(p["t0"] * a[0] + p["t1"] * a[1] + p["t2"] * a[2] + p["t3"] * a[3])
        dxy = float(state[0]) * 70.0
        xi = (float(state[2]) - 0.5) * 2.0 * math.pi
        yaw_meas = (float(state[5]) - 0.5) * 2.0 * N.YAW_MAX

        v_goal = p["v_max"] * float(np.clip(1.0 - abs(xi) / p["goal_v_span"], 0.1, 1.0))
        if dxy < 4.0:
            v_goal = min(v_goal, 0.4 + 0.4 * dxy)
        brake = float(np.clip(danger / p["brake"], 0.0, 1.0))
        # a creep speed keeps it moving past what it avoids, but not into what is very near
        creep = min(v_goal, p["v_min"]) * (1.0 - float(np.clip(danger / p["stop"], 0.0, 1.0)))
        v = max(creep, v_goal * (1.0 - brake))

        goal_yaw = float(np.clip(p["goal_gain"] * xi, -p["goal_frac"] * N.YAW_MAX, p["goal_frac"] * N.YAW_MAX))
        w_turn = float(np.clip(threat / p["turn"], 0.0, 1.0))
        if abs(yaw_meas) > p["commit"] * N.YAW_MAX:
            s = 1.0 if yaw_meas > 0 else -1.0
        elif abs(xi) > math.radians(p["side_deg"]):
            s = 1.0 if xi > 0 else -1.0
        else:
            s = 1.0
        yaw = (1.0 - w_turn) * goal_yaw + w_turn * s * N.YAW_MAX

        out = [v / (N.V_MAX / 2.0) - 1.0, yaw / N.YAW_MAX]
        if self.actions == 3:
            # height above the goal's: cruise when clear, climb when avoiding, glide down
            # over the last metres (d_z and d_xy are state inputs)
            d_z = (float(state[1]) - 0.5) * 10.0
            target = (1.0 - w_turn) * p["cruise"] + w_turn * p["climb"]
            target = min(target, max(0.0, 0.7 * (dxy - 1.5)))
            out.insert(1, float(np.clip(p["vz_gain"] * (target - d_z), -1.0, 1.0)))
        return np.array(out, dtype=np.float32).clip(-1.0, 1.0)


_WORKER_ENV = None


def _init_worker(task: str) -> None:
    global _WORKER_ENV
    _WORKER_ENV = N.NavEnv(**N.world_args(task))


def _fly_worker(job) -> dict:
    p, seeds = job
    return fly(_WORKER_ENV, p, seeds)


def fly(env: N.NavEnv, p: dict, seeds) -> dict:
    ex = GapExpert(2 if env.actions == 2 else 3, p)
    res = [N.rollout(env, ex, s) for s in seeds]
    return N.summarise(res)


def score(s: dict) -> float:
    """What the search maximises: success, crashes weigh double."""
    return s["success"] - 2.0 * s["crash"]


def space(actions: int) -> list:
    return PARAMS + (PARAMS_3 if actions == 3 else [])


def to_vec(p: dict, actions: int) -> np.ndarray:
    return np.array([(p[n] - lo) / (hi - lo) for n, _, lo, hi in space(actions)])


def from_vec(x, actions: int) -> dict:
    return {n: float(lo + np.clip(v, 0.0, 1.0) * (hi - lo)) for v, (n, _, lo, hi) in zip(x, space(actions))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["search", "probe"])
    ap.add_argument("--task", default="trees", choices=["trees", "stones4", "stones"])
    ap.add_argument("--params", help="JSON file with parameters (probe; search start)")
    ap.add_argument("--episodes", type=int, default=24, help="episodes per candidate / probe")
    ap.add_argument("--seed0", type=int, default=4_000_000)
    ap.add_argument("--generations", type=int, default=30)
    ap.add_argument("--popsize", type=int, default=10)
    ap.add_argument("--sigma", type=float, default=0.15)
    ap.add_argument("--workers", type=int, default=2, help="processes flying candidates")
    ap.add_argument("--out", default="gap-expert.json")
    args = ap.parse_args()

    env = N.NavEnv(**N.world_args(args.task))
    p0 = dict(DEFAULTS)
    if args.params:
        p0.update(json.loads(Path(args.params).read_text())["params"])
    if args.mode == "probe":
        t0 = time.time()
        s = fly(env, p0, range(args.seed0, args.seed0 + args.episodes))
        s["wall_s"] = round(time.time() - t0, 1)
        print(json.dumps(s), flush=True)
        return

    import cma
    from multiprocessing import Pool

    pool = Pool(args.workers, initializer=_init_worker, initargs=(args.task,))

    es = cma.CMAEvolutionStrategy(to_vec(p0, env.actions), args.sigma,
                                  {"popsize": args.popsize, "bounds": [0.0, 1.0], "seed": 7, "verbose": -9})
    best = (-1e9, p0, None)
    for gen in range(args.generations):
        # a fresh seed block per generation: the search cannot fit a fixed set of worlds
        seeds = range(args.seed0 + gen * args.episodes, args.seed0 + (gen + 1) * args.episodes)
        xs = es.ask()
        t0 = time.time()
        mean_p = from_vec(es.mean, env.actions)
        jobs = [(from_vec(x, env.actions), list(seeds)) for x in xs] + [(mean_p, list(seeds))]
        outs = pool.map(_fly_worker, jobs, chunksize=1)
        fits = []
        for x, s in zip(xs, outs):
            fits.append(-score(s))
            if score(s) > best[0]:
                best = (score(s), from_vec(x, env.actions), s)
        es.tell(xs, fits)
        ms = outs[-1]
        print(json.dumps({"gen": gen, "best_in_gen": -min(fits), "mean_score": score(ms), "mean": ms,
                          "wall_s": round(time.time() - t0, 1)}), flush=True)
        Path(args.out).write_text(json.dumps({"task": args.task, "params": mean_p, "gen": gen,
                                              "mean_summary": ms, "best_single": best[2],
                                              "best_single_params": best[1]}, indent=1))


if __name__ == "__main__":
    main()
