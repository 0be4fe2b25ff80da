#!/usr/bin/env python3
"""Fly the privileged lateral expert alone (no student) and print its outcome counts:
how good is the teacher, per turn-direction rule (``--side``), and what a depth-blind
flight (``blind``: same height and speed, no avoidance) scores. Seeds 2 900 000.. by
default (disjoint from training 3 000 000.., validation 2 950 000.., report 100000..)."""
from __future__ import annotations

import argparse
import json
import time

import navlib as N


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--task", choices=["trees", "stones4", "stones"], required=True)
    ap.add_argument("--sides", default="memory,free,right,blind")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed0", type=int, default=2_900_000)
    ap.add_argument("--cruise-h", type=float, default=3.3)
    ap.add_argument("--kw", default="{}", help="extra LateralExpert keyword arguments, JSON")
    args = ap.parse_args()
    wa = N.world_args(args.task)
    env = N.NavEnv(**wa)
    for side in args.sides.split(","):
        ex = N.make_expert(env, "trees" if args.task == "trees" else "stones", side, cruise_h=args.cruise_h,
                           **json.loads(args.kw))
        t0 = time.time()
        res = [N.rollout(env, ex, args.seed0 + k) for k in range(args.episodes)]
        s = N.summarise(res)
        dt = time.time() - t0
        s.update(side=side, task=args.task, cruise_h=args.cruise_h, kw=args.kw, steps_per_s=round(s["steps"] / dt),
                 mean_steps=round(s["steps"] / len(res), 1))
        print(json.dumps(s), flush=True)


if __name__ == "__main__":
    main()
