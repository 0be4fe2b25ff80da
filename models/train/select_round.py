#!/usr/bin/env python3
"""Pick the shipped actor among a dagger.py run's rounds with the Rust policy code, and
draw the training curve.

Every round's checkpoint is exported (export_actor.py) and flown by `sim-harness eval` on
a *validation* block of seeds (default 1950000..1950099): disjoint from the training seeds
(10^6 * seed + 0..~300, and the Python validation 10^6 * seed + 900000..) and from the
seeds of the reported evaluation (100000..100099, models/EVAL.md), so the report is not
selected on its own test set. The best round (success, then fewest crashes, then shortest
mean time) is re-exported to `--out` with the selection in its provenance.

The curve (`--curve`): mean episode reward and success / crash / timeout rates against
environment steps collected, for the Python validation flown during training (20 held-out
episodes a round) and the Rust validation here (100 episodes a round).
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))
import export_actor  # noqa: E402


def sim_eval(binary: Path, model: Path, seed: int, episodes: int, world: str) -> dict:
    cmd = [str(binary), "eval", "--episodes", str(episodes), "--seed", str(seed), "--world", world,
           "--model", str(model)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [int(r["env_steps"]) for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(x, [float(r["val_reward"]) for r in rows], "o-", label="Python validation (20 ep.)")
    ax[0].plot(x, [float(r["round_reward"]) for r in rows], "s--", label="flown in the round (DAgger mix)")
    if "rust_mean_reward" in rows[0]:
        ax[0].plot(x, [r["rust_mean_reward"] for r in rows], "d-", label="sim-harness eval validation (100 ep.)")
    ax[0].set_xlabel("environment steps collected")
    ax[0].set_ylabel("mean episode reward")
    ax[0].legend(fontsize=8)
    ax[1].plot(x, [100 * float(r["val_success"]) for r in rows], "o-", label="success, Python validation")
    ax[1].plot(x, [100 * r["rust_success_rate"] for r in rows], "d-", label="success, sim-harness eval validation")
    ax[1].plot(x, [100 * r["rust_crash_rate"] for r in rows], "x-", label="crash, sim-harness eval validation")
    ax[1].plot(x, [100 * r["rust_timeout_rate"] for r in rows], "^-", label="timeout, sim-harness eval validation")
    ax[1].set_xlabel("environment steps collected")
    ax[1].set_ylabel("% of episodes")
    ax[1].set_ylim(-3, 103)
    ax[1].legend(fontsize=8)
    for a in ax:
        for r in rows:
            a.annotate(f"r{r['round']}", (int(r["env_steps"]), a.get_ylim()[0]), fontsize=6, ha="center",
                       va="bottom", color="grey")
    fig.suptitle("xnav actor, stones world: DAgger rounds from a privileged fly-over expert "
                 "(round 0 = behaviour cloning)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--sim-harness", type=Path, default=ROOT / "target" / "release" / "sim-harness")
    ap.add_argument("--world", default="stones")
    ap.add_argument("--val-seed", type=int, default=1_950_000)
    ap.add_argument("--val-episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "xnav-actor.onnx")
    ap.add_argument("--curve", type=Path, default=HERE / "curve.png")
    ap.add_argument("--training-commit", default=None, help="override the commit logged by dagger.py")
    ap.add_argument("--note", default="")
    args = ap.parse_args()

    rows = list(csv.DictReader(open(args.run / "curve.csv")))
    t0 = time.time()
    for r in rows:
        k = int(r["round"])
        onnx = args.run / f"actor_r{k}.onnx"
        export_actor.export(args.run / f"actor_r{k}.pt", onnx, args.world, args.run)
        s = sim_eval(args.sim_harness, onnx, args.val_seed, args.val_episodes, args.world)
        n = s["episodes"]
        r.update({"rust_success_rate": s["success_rate"], "rust_crash_rate": s["crash_rate"],
                  "rust_timeout_rate": s["timeout"] / n, "rust_out_of_area_rate": s["out_of_area"] / n,
                  "rust_mean_time_s": s["mean_time_s"], "rust_min_obstacle_m": s["min_obstacle_m"]})
        print(json.dumps({"round": k, "validation": s}), flush=True)
    # sim-harness eval prints no mean reward; the Python validation reward is on the curve
    best = max(rows, key=lambda r: (r["rust_success_rate"], -r["rust_crash_rate"], -r["rust_mean_time_s"]))
    k = int(best["round"])
    sel = {"selected_round": k, "selection": f"sim-harness eval --episodes {args.val_episodes} --seed "
           f"{args.val_seed} --world {args.world} (validation seeds, not the reported eval seeds)",
           "selection_result": {key: best[key] for key in best if key.startswith("rust_")}}
    if args.note:
        sel["note"] = args.note
    info = export_actor.export(args.run / f"actor_r{k}.pt", args.out, args.world, args.run, sel,
                               args.training_commit)
    with open(args.run / "selection.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    plot(rows, args.curve)
    print(json.dumps({**sel, **info, "curve": str(args.curve), "select_wall_s": round(time.time() - t0, 1)}))


if __name__ == "__main__":
    main()
