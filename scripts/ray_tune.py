#!/usr/bin/env python3
"""Ray Tune sweep over the Gymnasium env: tune a scripted depth-reactive controller.

Each trial flies `--episodes` episodes of `xnav/Stones-v0` (or `--world trees`) with the
2-action height-hold interface (forward speed, yaw rate) and a controller of four
parameters: cruise `speed` (share of the top forward speed), `goal_gain` (yaw toward the
goal bearing), `avoid_gain` (yaw away from the side that is nearer than the empty-world
reference image) and `brake` (slow down for what is ahead). Every trial flies the same
seeds (`--seed` ..), so trials differ only by their parameters. After each episode the
trial reports its running `success_rate`, `crash_rate`, `mean_time_s` and `episodes` to
Tune; Tune samples the parameters (random search, `--search-seed` makes the sample
reproducible) and its ASHA scheduler stops trials that fall behind (`--no-asha` to fly all
to the end). The trial function is where a short training run would go instead: a
training-seed sweep is the same Tuner with `tune.grid_search(seeds)` in `param_space`.

Last stdout line: JSON with each trial's parameters and results and the best trial.
Local: `ray_tune.py --trials 16 --episodes 20 --num-cpus 2`; cluster: `--address auto`,
with xnav_gym installed in the same Python environment on every node (e.g. the wheel from
`maturin build --release`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from typing import Any

import numpy as np
import ray
from ray import tune


def controller(obs: dict[str, np.ndarray], ref: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Action in tanh units (forward, yaw rate) from the network's observation."""
    # Nearer than the empty world (near = 1): obstacles, not the ground.
    near = np.clip(obs["depth"][0] - ref - 0.05, 0.0, None).max(axis=0)  # per column
    w = near.shape[0]
    left, right = near[: w // 2].mean(), near[w // 2:].mean()
    ahead = near[w * 3 // 10: w * 7 // 10].max()
    xi = (float(obs["state"][2]) - 0.5) * 2.0  # goal bearing / pi, + = goal to the right
    yaw = p["goal_gain"] * xi + p["avoid_gain"] * (left - right)
    v = p["speed"] * max(0.0, 1.0 - p["brake"] * ahead)
    return np.array([2.0 * v - 1.0, np.clip(yaw, -1.0, 1.0)], dtype=np.float32)


def make_env(env_id: str, max_steps: int | None):
    """The height-hold env the controller flies, and its empty-world reference image."""
    import gymnasium as gym
    import xnav_gym  # noqa: F401  (registers the ids in this worker)

    cfg = {"max_steps": max_steps} if max_steps else None
    env = gym.make(env_id, actions="height_hold", config=cfg).unwrapped
    return env, env.reference_depth()


def start_ray(address: str | None, num_cpus: int | None) -> None:
    """An existing cluster at `address`, else a fresh local instance (even when this
    machine runs a cluster already)."""
    init: dict[str, Any] = {"include_dashboard": False}
    if address is not None:
        ray.init(address=address, **init)
    else:
        ray.init(address="local", num_cpus=num_cpus, **init)


def trial(config: dict[str, Any]) -> None:
    """Fly the trial's episodes, reporting the running results after each."""
    env, ref = make_env(config["env_id"], config["max_steps"])
    counts = {"success": 0, "crash": 0}
    time_s = 0.0
    for i in range(config["episodes"]):
        obs, _ = env.reset(seed=config["seed"] + i)
        info: dict[str, Any] = {}
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(controller(obs, ref, config))
            done = term or trunc
        outcome = info.get("outcome")
        if outcome in counts:
            counts[outcome] += 1
        time_s += float(env.metrics()["time_s"])
        n = i + 1
        tune.report({"episodes": n, "success_rate": counts["success"] / n,
                     "crash_rate": counts["crash"] / n, "mean_time_s": time_s / n})


PARAMS = ("speed", "goal_gain", "avoid_gain", "brake")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--episodes", type=int, default=10, help="episodes per trial")
    ap.add_argument("--seed", type=int, default=0, help="first episode seed of every trial")
    ap.add_argument("--world", choices=["stones", "trees"], default="stones")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="episode length cap (control steps; default: the env's, 400)")
    ap.add_argument("--search-seed", type=int, default=0, help="seed of Tune's random search")
    ap.add_argument("--no-asha", action="store_true", help="fly every trial to the end")
    ap.add_argument("--address", default=None, help="an existing Ray cluster; default: local")
    ap.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local instance")
    ap.add_argument("--storage", default=None,
                    help="Tune's results directory (default: a fresh temporary one)")
    a = ap.parse_args(argv)
    if a.trials < 1 or a.episodes < 1:
        ap.error("--trials and --episodes must be >= 1")
    start_ray(a.address, a.num_cpus)
    space = {
        "speed": tune.uniform(0.3, 1.0),
        "goal_gain": tune.uniform(0.5, 4.0),
        "avoid_gain": tune.uniform(0.0, 8.0),
        "brake": tune.uniform(0.0, 1.0),
        "env_id": "xnav_gym:xnav/" + a.world.capitalize() + "-v0",
        "episodes": a.episodes,
        "seed": a.seed,
        "max_steps": a.max_steps,
    }
    scheduler = None if a.no_asha else tune.schedulers.ASHAScheduler(
        time_attr="episodes", max_t=a.episodes, grace_period=max(1, a.episodes // 4))
    storage = os.path.abspath(a.storage or tempfile.mkdtemp(prefix="xnav-tune-"))
    tuner = tune.Tuner(
        trial,
        param_space=space,
        tune_config=tune.TuneConfig(
            metric="success_rate", mode="max", num_samples=a.trials, scheduler=scheduler,
            search_alg=tune.search.BasicVariantGenerator(random_state=a.search_seed)),
        run_config=tune.RunConfig(name="xnav-tune", storage_path=storage, verbose=1),
    )
    grid = tuner.fit()
    rows = []
    for r in grid:
        if r.error is not None:
            print(f"ray_tune: a trial failed: {r.error}", file=sys.stderr)
            return 1
        m = r.metrics
        rows.append({**{k: r.config[k] for k in PARAMS},
                     **{k: m[k] for k in ("episodes", "success_rate", "crash_rate", "mean_time_s")}})
    for row in rows:
        print("[ray_tune] " + " ".join(f"{k} {v:.3g}" for k, v in row.items()), file=sys.stderr)
    # Best of the trials that flew every episode (ASHA's stopped ones flew fewer).
    full = [r for r in rows if r["episodes"] == a.episodes] or rows
    best = max(full, key=lambda r: (r["success_rate"], -r["crash_rate"]))
    out = {"world": a.world, "episodes": a.episodes, "seed": a.seed, "trials": rows,
           "best": best}
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
