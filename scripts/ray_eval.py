#!/usr/bin/env python3
"""Sharded `sim-harness eval` over Ray tasks: one evaluation, many machines.

Episode i of `sim-harness eval --seed S` flies seed S + i and depends on nothing else, so
`--episodes N --seed S` splits into shards of `--shard-episodes K` consecutive seeds. Each
shard is one Ray task that runs the `sim-harness` binary on its seed range with the eval
flags passed through unchanged; the shards' summary lines are merged into one summary
with the fields and meaning of a single run over all N seeds:

* counts (`episodes`, `success`, `crash`, `timeout`, `out_of_area`, `near_ticks`,
  `near_cnn_led_ticks`) are summed; `success_rate`, `crash_rate` and
  `near_cnn_led_share` are recomputed from the summed counts as eval computes them
  (a quotient of two exact integers, so they are bit for bit those of one run);
  `min_obstacle_m` is the min of the shards' mins (also bit for bit).
* `mean_time_s`, `mean_path_m`: eval divides the f64 sum of the episodes' f32 values by
  n (that sum is exact, so independent of order, while it stays under about 2^29 times
  the smallest nonzero value). A shard reports only its rounded mean, so its sum is
  taken back as mean * n, the shard sums are added with `math.fsum` and divided by N:
  the result can differ from one run's in the last bit or two (relative difference
  under 1e-15). The other fields, bar the wall-clock rate, never differ.
* `steps_per_s` is the aggregate rate: the shards' steps (each shard's rate times the wall
  time of its `sim-harness` process, which includes the process start and model load)
  over the wall time of the whole sharded run, from first submission to last result.

Last stdout line: the merged JSON summary. Stderr: one line per finished shard.

Local: `ray_eval.py --episodes 1000 --num-cpus 2 --model models/xnav-actor.onnx`.
Cluster (`ray start --head` on one node, `ray start --address HEAD:6379` on the others):
`ray_eval.py --address auto ...` on a cluster node. Every node needs the binary, the model
and any `--config` file: shards run in the driver's working directory, which must then
exist with the same contents on every node (a shared file system), or, with
`--working-dir DIR`, in a copy of DIR that Ray uploads to every node (`runtime_env`
`working_dir`, at most 512 MiB zipped); relative paths are taken from there.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from typing import Any

import ray

#: The summary fields of `sim-harness eval`, in its order, and how each merges.
FIELDS = {
    "episodes": "sum", "success": "sum", "crash": "sum", "timeout": "sum",
    "out_of_area": "sum", "success_rate": "ratio", "crash_rate": "ratio",
    "mean_time_s": "mean", "mean_path_m": "mean", "min_obstacle_m": "min",
    "steps_per_s": "rate", "near_ticks": "sum", "near_cnn_led_ticks": "sum",
    "near_cnn_led_share": "ratio",
}


def shards(episodes: int, seed: int, per_shard: int) -> list[tuple[int, int]]:
    """(first seed, episodes) of each shard, in seed order."""
    return [(seed + k, min(per_shard, episodes - k)) for k in range(0, episodes, per_shard)]


def merge(parts: list[dict[str, Any]], walls: list[float], total_wall_s: float) -> dict[str, Any]:
    """One summary from the shards' summaries (seed order) and their process wall times."""
    for p in parts:
        if set(p) != set(FIELDS):
            extra = sorted(set(p) ^ set(FIELDS))
            raise ValueError(f"summary fields {extra} differ from those this merge knows")
    s: dict[str, Any] = {}
    for k, how in FIELDS.items():
        if how == "sum":
            s[k] = sum(int(p[k]) for p in parts)
    n = s["episodes"]
    nf = max(n, 1)
    s["success_rate"] = s["success"] / nf
    s["crash_rate"] = s["crash"] / nf
    for k in ("mean_time_s", "mean_path_m"):
        s[k] = math.fsum(float(p[k]) * int(p["episodes"]) for p in parts) / nf
    s["min_obstacle_m"] = min(float(p["min_obstacle_m"]) for p in parts)
    steps = math.fsum(float(p["steps_per_s"]) * w for p, w in zip(parts, walls))
    s["steps_per_s"] = steps / total_wall_s if total_wall_s > 0 else 0.0
    near = s["near_ticks"]
    s["near_cnn_led_share"] = s["near_cnn_led_ticks"] / near if near > 0 else 0.0
    return {k: s[k] for k in FIELDS}


@ray.remote
def run_shard(cmd: list[str], cwd: str | None) -> tuple[dict[str, Any], float]:
    """Run one `sim-harness eval` shard in `cwd`; its summary and the process's wall time."""
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    wall = time.monotonic() - t0
    if r.returncode != 0:
        tail = "\n".join(r.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"{' '.join(cmd)} exited with {r.returncode}:\n{tail}")
    lines = r.stdout.strip().splitlines()
    if not lines:
        raise RuntimeError(f"{' '.join(cmd)} printed no summary")
    return json.loads(lines[-1]), wall


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shard-episodes", type=int, default=100,
                    help="episodes per Ray task (default 100)")
    ap.add_argument("--sim-harness", default="target/release/sim-harness",
                    help="the sim-harness binary (on every node)")
    ap.add_argument("--address", default=None,
                    help="an existing Ray cluster (`auto`, `HOST:6379`); default: start a local one")
    ap.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local instance")
    ap.add_argument("--working-dir", default=None,
                    help="upload this directory to every node; paths stay relative to it")
    # Passed through to every shard unchanged.
    ap.add_argument("--world")
    ap.add_argument("--model")
    ap.add_argument("--ceiling")
    ap.add_argument("--depth-ablation")
    ap.add_argument("--density")
    ap.add_argument("--config")
    ap.add_argument("--jobs", type=int, default=1,
                    help="threads per shard; each task reserves this many Ray CPUs")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.shard_episodes < 1 or a.seed < 0 or a.jobs < 1:
        ap.error("--episodes, --shard-episodes and --jobs must be >= 1, --seed >= 0")
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    # Shards run in the driver's working directory (or the uploaded one), so relative
    # paths mean there what they mean here.
    cwd = None if a.working_dir else os.getcwd()
    binary = a.sim_harness if os.path.isabs(a.sim_harness) else os.path.join(".", a.sim_harness)
    if a.address is None and not a.working_dir and not os.access(binary, os.X_OK):
        sys.exit(f"ray_eval: no sim-harness binary at {binary} (--sim-harness)")
    passed = ["--jobs", str(a.jobs)]
    for flag in ("world", "model", "ceiling", "depth_ablation", "density", "config"):
        v = getattr(a, flag)
        if v is not None:
            passed += ["--" + flag.replace("_", "-"), str(v)]
    init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if a.working_dir:
        init["runtime_env"] = {"working_dir": a.working_dir}
    if a.address is not None:
        ray.init(address=a.address, **init)
    else:
        # "local": a fresh instance even when this machine runs a cluster already.
        ray.init(address="local", num_cpus=a.num_cpus, **init)
    plan = shards(a.episodes, a.seed, a.shard_episodes)
    t0 = time.monotonic()
    task = run_shard.options(num_cpus=a.jobs)
    refs = [task.remote([binary, "eval", "--episodes", str(n), "--seed", str(s), *passed], cwd)
            for s, n in plan]
    index = {r: k for k, r in enumerate(refs)}
    results: list[Any] = [None] * len(refs)
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        k = index[done[0]]
        try:
            results[k] = ray.get(done[0])
        except Exception as e:  # a shard failed: the merged summary would be wrong
            for r in pending:
                ray.cancel(r, force=True)
            print(f"ray_eval: shard {k + 1} (seeds {plan[k][0]}..) failed: {e}", file=sys.stderr)
            return 1
        s, wall = results[k]
        first, n = plan[k]
        print(f"[ray_eval] shard {k + 1}/{len(plan)} seeds {first}..{first + n - 1}: "
              f"{s['success']}/{s['episodes']} success, {s['crash']} crash, "
              f"{wall:.1f} s ({len(plan) - len(pending)}/{len(plan)} done, "
              f"{time.monotonic() - t0:.1f} s)", file=sys.stderr, flush=True)
    total = time.monotonic() - t0
    merged = merge([r[0] for r in results], [r[1] for r in results], total)
    print(json.dumps(merged), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
