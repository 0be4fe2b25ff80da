#!/usr/bin/env python3
"""Training-seed sweep over Ray Tune: one learner per trial, on the Gymnasium env.

Each trial *trains*: the cross-entropy method (CEM) over the four parameters of
`ray_tune.controller` (cruise speed, goal gain, avoidance gain, brake), starting from the
same mean and spread in every trial. Per iteration it samples `--population` candidates
(from the trial's own training seed), flies each on `--episodes` training episodes
(seeds `--train-seed` + ..., fresh ones every iteration), keeps the best `--elite` by mean
episode return, and refits the mean and spread to them. After every iteration the current
mean is judged on `--val-episodes` held-out episodes (seeds `--val-seed` + ..., the same for
every trial and iteration, disjoint from the training seeds) and reported to Tune, so
Tune's results hold each trial's learning curve. The sweep itself is the Tuner's
`tune.grid_search` over `--seeds` training seeds (and `--sigma` starting spreads): how much
a result depends on the training seed is what such a sweep is for.

Why CEM and not the paper's TD3: a trial here must fit in seconds to minutes on a CPU
worker, and the env is what is being scaled; a TD3 trial (`xnav-train td3`, a command
line per trial) plugs into the same `trial` function.

Last stdout line: JSON with each trial's training seed, spread, curve (per iteration:
`train_return`, `val_success_rate`, `val_crash_rate`) and final parameters, and the
spread of the final validation success over seeds. Local: `ray_train_sweep.py --seeds 4
--num-cpus 2`; cluster: `--address auto` (xnav_gym installed on every node).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from typing import Any

import numpy as np
from ray import tune

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ray_tune import PARAMS, controller, make_env, start_ray  # noqa: E402

# Starting mean and the bounds each parameter is clipped to (as ray_tune's search space).
START = np.array([0.6, 2.0, 3.0, 0.5])
LOW = np.array([0.3, 0.5, 0.0, 0.0])
HIGH = np.array([1.0, 4.0, 8.0, 1.0])


def fly(env, ref: np.ndarray, p: np.ndarray, seed: int) -> tuple[float, str | None]:
    """One episode with parameters `p`: (return, outcome)."""
    params = dict(zip(PARAMS, map(float, p)))
    obs, _ = env.reset(seed=seed)
    total, done, info = 0.0, False, {}
    while not done:
        obs, reward, term, trunc, info = env.step(controller(obs, ref, params))
        total += float(reward)
        done = term or trunc
    return total, info.get("outcome")


def trial(config: dict[str, Any]) -> None:
    """CEM from the trial's training seed; reports the curve to Tune per iteration."""
    env, ref = make_env(config["env_id"], config["max_steps"])
    rng = np.random.default_rng(config["train_seed"])
    mu = START.copy()
    sd = config["sigma"] * (HIGH - LOW)
    next_seed = config["train_seed_base"] + config["train_seed"] * 1_000_000
    for it in range(config["iterations"]):
        cands = np.clip(mu + sd * rng.standard_normal((config["population"], len(mu))), LOW, HIGH)
        seeds = list(range(next_seed, next_seed + config["episodes"]))
        next_seed += config["episodes"]
        returns = np.array([np.mean([fly(env, ref, c, s)[0] for s in seeds]) for c in cands])
        elite = cands[np.argsort(-returns)[: config["elite"]]]
        mu = elite.mean(axis=0)
        sd = elite.std(axis=0) + 0.02 * (HIGH - LOW)  # a floor keeps it searching
        outs = [fly(env, ref, mu, config["val_seed"] + k)[1] for k in range(config["val_episodes"])]
        n = len(outs)
        tune.report({"iteration": it + 1, "train_return": float(returns.max()),
                     "val_success_rate": outs.count("success") / n,
                     "val_crash_rate": outs.count("crash") / n,
                     **{f"p_{k}": float(v) for k, v in zip(PARAMS, mu)}})


def judge(a: argparse.Namespace) -> int:
    """Fly one trial's final parameters on a seed range (e.g. the report seeds)."""
    with open(a.judge) as f:
        sweep = json.loads(f.read().strip().splitlines()[-1])
    t = next((t for t in sweep["trials"] if t["train_seed"] == a.judge_trial), None)
    if t is None:
        print(f"ray_train_sweep: no trial with training seed {a.judge_trial} in {a.judge}", file=sys.stderr)
        return 2
    p = np.array([t["final"][k] for k in PARAMS])
    env, ref = make_env("xnav_gym:xnav/" + sweep["world"].capitalize() + "-v0", a.max_steps)
    outs = [fly(env, ref, p, a.judge_seed + k)[1] for k in range(a.judge_episodes)]
    n = len(outs)
    print(json.dumps({"world": sweep["world"], "train_seed": a.judge_trial, "params": t["final"],
                      "episodes": n, "seed": a.judge_seed,
                      **{o: outs.count(o) for o in ("success", "crash", "timeout", "out_of_area")}}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="training seeds 0..N-1 (one trial each)")
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.25],
                    help="starting spread(s), share of each parameter's range (a grid axis)")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--population", type=int, default=8)
    ap.add_argument("--elite", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=3, help="training episodes per candidate")
    ap.add_argument("--val-episodes", type=int, default=10)
    ap.add_argument("--train-seed", type=int, default=7_000_000, help="first training episode seed")
    ap.add_argument("--val-seed", type=int, default=7_900_000, help="first held-out episode seed")
    ap.add_argument("--world", choices=["stones", "trees"], default="trees")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="episode length cap (control steps; default: the env's, 400)")
    ap.add_argument("--address", default=None, help="an existing Ray cluster; default: local")
    ap.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local instance")
    ap.add_argument("--storage", default=None,
                    help="Tune's results directory (default: a fresh temporary one)")
    ap.add_argument("--judge", default=None, metavar="SWEEP_JSON",
                    help="no sweep: fly the final parameters of --judge-trial from a sweep's "
                         "output (its last JSON line) on --judge-episodes from --judge-seed, "
                         "one process, and print one summary line")
    ap.add_argument("--judge-trial", type=int, default=0, help="training seed of the trial to judge")
    ap.add_argument("--judge-seed", type=int, default=100_000)
    ap.add_argument("--judge-episodes", type=int, default=100)
    a = ap.parse_args(argv)
    if a.judge is not None:
        return judge(a)
    if min(a.seeds, a.iterations, a.population, a.episodes, a.val_episodes) < 1:
        ap.error("--seeds, --iterations, --population, --episodes and --val-episodes must be >= 1")
    if not 1 <= a.elite <= a.population:
        ap.error("--elite must be between 1 and --population")
    if any(not 0.0 < s <= 1.0 for s in a.sigma):
        ap.error("--sigma values must be in (0, 1]")
    used = a.iterations * a.episodes
    if used > 1_000_000:
        ap.error("--iterations x --episodes must stay under 1 000 000 (each seed's block)")
    for s in range(a.seeds):
        lo = a.train_seed + s * 1_000_000
        if lo < a.val_seed + a.val_episodes and a.val_seed < lo + used:
            ap.error(f"training seed {s}'s episodes ({lo}..) overlap the held-out seeds: "
                     "move --train-seed or --val-seed")
    start_ray(a.address, a.num_cpus)
    space = {
        "train_seed": tune.grid_search(list(range(a.seeds))),
        "sigma": tune.grid_search(a.sigma),
        "train_seed_base": a.train_seed,
        "val_seed": a.val_seed,
        "iterations": a.iterations,
        "population": a.population,
        "elite": a.elite,
        "episodes": a.episodes,
        "val_episodes": a.val_episodes,
        "max_steps": a.max_steps,
        "env_id": "xnav_gym:xnav/" + a.world.capitalize() + "-v0",
    }
    storage = os.path.abspath(a.storage or tempfile.mkdtemp(prefix="xnav-sweep-"))
    tuner = tune.Tuner(
        trial,
        param_space=space,
        tune_config=tune.TuneConfig(metric="val_success_rate", mode="max"),
        run_config=tune.RunConfig(name="xnav-train-sweep", storage_path=storage, verbose=1),
    )
    grid = tuner.fit()
    rows = []
    for r in grid:
        if r.error is not None:
            print(f"ray_train_sweep: a trial failed: {r.error}", file=sys.stderr)
            return 1
        curve = [{k: h[k] for k in ("iteration", "train_return", "val_success_rate", "val_crash_rate")}
                 for h in r.metrics_dataframe.sort_values("iteration").to_dict("records")]
        rows.append({"train_seed": r.config["train_seed"], "sigma": r.config["sigma"], "curve": curve,
                     "final": {k: r.metrics[f"p_{k}"] for k in PARAMS}})
    rows.sort(key=lambda r: (r["sigma"], r["train_seed"]))
    for row in rows:
        last = row["curve"][-1]
        print(f"[ray_train_sweep] seed {row['train_seed']} sigma {row['sigma']}: "
              f"val success {last['val_success_rate']:.2f} crash {last['val_crash_rate']:.2f}",
              file=sys.stderr)
    finals = [r["curve"][-1]["val_success_rate"] for r in rows]
    out = {"world": a.world, "iterations": a.iterations, "val_episodes": a.val_episodes,
           "trials": rows, "final_val_success": {"mean": float(np.mean(finals)),
                                                  "min": float(np.min(finals)),
                                                  "max": float(np.max(finals))}}
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
