#!/usr/bin/env python3
"""Measure the privileged expert of dagger.py alone on training-range seeds (no network)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import dagger  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", default="stones")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed0", type=int, default=7_000_000)
    ap.add_argument("--cruise-dz", type=float, default=None)
    args = ap.parse_args()
    import xnav_gym

    env = xnav_gym.XnavEnv(world=args.world)
    ex = dagger.Expert(env)
    if args.cruise_dz is not None:
        ex.cruise_dz = args.cruise_dz
    t0 = time.time()
    res = [dagger.rollout(env, ex, args.seed0 + k) for k in range(args.episodes)]
    outs = [r["outcome"] for r in res]
    steps = sum(r["steps"] for r in res)
    print(json.dumps({"world": args.world, "episodes": args.episodes,
                      "outcomes": {o: outs.count(o) for o in sorted(set(outs))},
                      "mean_reward": round(sum(r["reward"] for r in res) / len(res), 2),
                      "mean_steps": steps / len(res),
                      "steps_per_s": round(steps / (time.time() - t0), 1)}))
    for k, r in enumerate(res):
        if r["outcome"] != "success":
            print(args.seed0 + k, r)


if __name__ == "__main__":
    main()
