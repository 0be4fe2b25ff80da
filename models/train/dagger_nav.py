#!/usr/bin/env python3
"""Stage 1 of "a policy that sees": DAgger from a privileged *lateral-avoidance* expert.

Tasks (``--task``):

* ``trees``: 2-action actor [v_xy, yaw_rate] in the trees world, start and goal at 5 m,
  the height held at 5 m by the firmware's controller (``navlib.hold_vz``);
* ``stones4``: 3-action actor in the stones world with the 4 m ceiling (``max_height_m``
  4): the expert cruises at ``--cruise-h`` (default 3.3 m) and passes every rock that
  reaches into its flight band at the side.

The expert (``navlib.LateralExpert``) knows the true pose, the goal and ray casts, but
does what the student can learn from its input: the student's CNN ends in a global
average pool, so it sees "how much near stuff is in view" and little of where; the
expert's avoidance is "near obstacle ahead -> slow down and turn", the turn direction
from the state (``--side memory``: the measured yaw rate, else the goal side) or
privileged (``--side free``), or fixed (``--side right``).

DAgger (Ross et al. 2011): round 0 flies the expert; later rounds fly the student with
probability 1 - beta, the expert labels every visited observation, the aggregate is
refitted (warm start). Validation after every fit on held-out seeds gives the curve.
Seeds: training ``--train-seed0`` + k (default 3 000 000 + ...), validation
``--val-seed0`` (default 2 950 000 + ...); the report seeds 100000..100099 are never
used here.
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

import navlib as N
from navlib import A

HERE = Path(__file__).resolve().parent


def fit(actor, buf, steps, batch, lr, log, seed):
    """Adam on the MSE to the expert's actions (targets clipped to +-0.97)."""
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.1)
    g = np.random.default_rng(seed)
    t0 = time.time()
    run = None
    for k in range(steps):
        idx = g.integers(0, buf.n, batch)
        depth = torch.from_numpy(buf.depth[idx].astype(np.float32)).contiguous(memory_format=torch.channels_last)
        state = torch.from_numpy(buf.state[idx])
        target = torch.from_numpy(buf.action[idx]).clamp(-0.97, 0.97)
        loss = (actor(depth, state) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        run = loss.item() if run is None else 0.98 * run + 0.02 * loss.item()
        if k % 250 == 0 or k == steps - 1:
            log(f"  fit {k}/{steps} loss {run:.4f} ({time.time() - t0:.0f} s)")
    return run, time.time() - t0


class HeadBuffer:
    """Aggregated DAgger data for a frozen CNN: the 14 head features (CNN features computed
    once, at collection) and the expert action; reservoir once full."""

    def __init__(self, cap: int, actions: int, cnn, seed: int = 12345):
        self.x = np.zeros((cap, A.HEAD_INPUTS), dtype=np.float32)
        self.action = np.zeros((cap, actions), dtype=np.float32)
        self.n = self.seen = 0
        self.cap = cap
        self.cnn = cnn
        self.rng = np.random.default_rng(seed)

    def add(self, depth, state, action) -> None:
        self.seen += 1
        if self.n < self.cap:
            i = self.n
            self.n += 1
        else:
            i = int(self.rng.integers(0, self.seen))
            if i >= self.cap:
                return
        with torch.no_grad():
            f = self.cnn(torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)[None]))[0].numpy()
        self.x[i, : A.CNN_FEATURES] = f
        self.x[i, A.CNN_FEATURES:] = state
        self.action[i] = action


def fit_head(actor, buf, steps, batch, lr, log, seed):
    """Adam on the MSE to the expert's actions, head only (the CNN is frozen)."""
    opt = torch.optim.Adam(actor.head.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.1)
    g = np.random.default_rng(seed)
    t0 = time.time()
    run = None
    for k in range(steps):
        idx = g.integers(0, buf.n, batch)
        x = torch.from_numpy(buf.x[idx])
        target = torch.from_numpy(buf.action[idx]).clamp(-0.97, 0.97)
        loss = (actor.head(x) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        run = loss.item() if run is None else 0.98 * run + 0.02 * loss.item()
        if k % 2000 == 0 or k == steps - 1:
            log(f"  fit {k}/{steps} loss {run:.4f} ({time.time() - t0:.0f} s)")
    return run, time.time() - t0


def plot_curve(rows, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["env_steps"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].plot(x, [r["val_reward"] for r in rows], "o-", label="student (validation)")
    ax[0].set_xlabel("environment steps collected")
    ax[0].set_ylabel("mean episode reward")
    ax[0].legend(fontsize=8)
    ax[1].plot(x, [100 * r["val_success"] for r in rows], "o-", label="success")
    ax[1].plot(x, [100 * r["val_crash"] for r in rows], "x-", label="crash")
    ax[1].plot(x, [100 * r["val_timeout"] for r in rows], "^-", label="timeout")
    ax[1].set_xlabel("environment steps collected")
    ax[1].set_ylabel("% of validation episodes")
    ax[1].set_ylim(-3, 103)
    ax[1].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", choices=["trees", "stones4"], required=True)
    ap.add_argument("--side", default="memory", choices=["memory", "free", "right", "gap"],
                    help="teacher: navlib.LateralExpert's turn rule, or gap = gap_expert.GapExpert")
    ap.add_argument("--gap-params", type=Path, default=None, help="--side gap: the tuned parameter JSON")
    ap.add_argument("--freeze-cnn", action="store_true",
                    help="train the head only (on CNN features computed at collection): thousands of steps/s")
    ap.add_argument("--init-cnn-area", action="store_true",
                    help="start the CNN as gap_expert.init_cnn (the teacher's area features)")
    ap.add_argument("--cruise-h", type=float, default=3.3, help="stones4: cruise height above ground (m)")
    ap.add_argument("--expert-kw", default="{}", help="LateralExpert keyword arguments, JSON")
    ap.add_argument("--seed", type=int, default=1, help="torch / DAgger mixing seed")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--fit-steps0", type=int, default=1500, help="gradient steps after round 0")
    ap.add_argument("--fit-steps", type=int, default=700, help="gradient steps after later rounds")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--buffer", type=int, default=90_000)
    ap.add_argument("--val-episodes", type=int, default=30)
    ap.add_argument("--train-seed0", type=int, default=3_000_000)
    ap.add_argument("--val-seed0", type=int, default=2_950_000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--init", type=Path, default=None, help="start from this actor state_dict (same action count)")
    ap.add_argument("--init-cnn", type=Path, default=None, help="copy only the CNN (and fc1/fc2) from this state_dict")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    logf = open(args.out / "log.txt", "a")

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    wa = N.world_args(args.task)
    env = N.NavEnv(**wa)
    n_act = wa["actions"]
    if args.side == "gap":
        import gap_expert as G

        expert = G.GapExpert(n_act, json.loads(args.gap_params.read_text())["params"])
    else:
        expert = N.make_expert(env, args.task, args.side, cruise_h=args.cruise_h, **json.loads(args.expert_kw))
    val_seeds = [args.val_seed0 + k for k in range(args.val_episodes)]
    actor = A.Actor(n_act)
    A.he_init(actor, torch.Generator().manual_seed(args.seed))
    if args.init:
        actor.load_state_dict(torch.load(args.init))
    if args.init_cnn:
        sd = torch.load(args.init_cnn)
        own = actor.state_dict()
        for k, v in sd.items():
            if k.startswith("cnn.") or k.startswith("head.fc1.") or k.startswith("head.fc2."):
                own[k] = v
        actor.load_state_dict(own)
    if args.init_cnn_area:
        import gap_expert as G

        G.init_cnn(actor)
    if args.freeze_cnn:
        for p in actor.cnn.parameters():
            p.requires_grad_(False)
        buf = HeadBuffer(args.buffer, n_act, actor.cnn)
    else:
        actor = actor.to(memory_format=torch.channels_last)
        buf = N.Buffer(args.buffer, n_act)
    root = HERE.parent.parent
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=root).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "models/train", "models/tools"],
                           capture_output=True, text=True, cwd=root).stdout.strip()
    log(f"start {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} args {json.dumps({k: str(v) for k, v in vars(args).items()})}")
    log(f"commit {head}{'-dirty' if dirty else ''}")
    log(f"env {json.dumps(wa)}")

    t_start = time.time()
    rows = []
    next_seed = args.train_seed0
    env_steps = 0
    env_time = fit_time = val_time = 0.0
    grad_steps = 0
    best = None
    for rnd in range(args.rounds + 1):
        beta = 1.0 if rnd == 0 else (0.5 ** rnd if rnd < 3 else 0.0)
        t0 = time.time()
        res = []
        for _ in range(args.episodes):
            res.append(N.rollout(env, expert, next_seed, actor=actor if rnd else None, beta=beta, rng=rng, buf=buf))
            next_seed += 1
        dt = time.time() - t0
        env_time += dt
        steps = sum(r["steps"] for r in res)
        env_steps += steps
        outs = [r["outcome"] for r in res]
        log(f"round {rnd} beta {beta:.3f}: flown {dict((o, outs.count(o)) for o in sorted(set(outs)))} "
            f"{steps} steps in {dt:.0f} s ({steps / dt:.0f} steps/s), buffer {buf.n}/{buf.seen}")
        n_fit = args.fit_steps0 if rnd == 0 else args.fit_steps
        fitter = fit_head if args.freeze_cnn else fit
        loss, ft = fitter(actor, buf, n_fit, args.batch, args.lr, log, args.seed * 1000 + rnd)
        fit_time += ft
        grad_steps += n_fit
        t0 = time.time()
        actor.eval()
        val = N.evaluate(env, actor, val_seeds)
        val_time += time.time() - t0
        row = {"round": rnd, "beta": beta, "env_steps": env_steps, "samples": buf.n, "grad_steps": grad_steps,
               "loss": round(loss, 5), "round_success": outs.count("success") / len(outs),
               "val_success": val["success"], "val_crash": val["crash"], "val_timeout": val["timeout"],
               "val_out_of_area": val["out_of_area"], "val_reward": val["reward"],
               "val_min_obstacle_m": val["min_obstacle_m"], "wall_s": round(time.time() - t_start, 1)}
        rows.append(row)
        log(json.dumps(row))
        torch.save(actor.state_dict(), args.out / f"actor_r{rnd}.pt")
        score = (val["success"], -val["crash"])
        if best is None or score >= best[0]:
            best = (score, rnd)
            torch.save(actor.state_dict(), args.out / "actor.pt")
        with open(args.out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        plot_curve(rows, args.out / "curve.png", f"DAgger, {args.task}, expert side={args.side} (Python validation)")

    wall = time.time() - t_start
    throughput = {
        "wall_s": round(wall, 1), "env_steps": env_steps,
        "rollout_steps_per_s": round(env_steps / env_time, 1),
        "grad_steps": grad_steps, "grad_steps_per_s": round(grad_steps / fit_time, 2), "batch": args.batch,
        "validation_s": round(val_time, 1), "best_round": best[1],
    }
    log("throughput " + json.dumps(throughput))
    (args.out / "summary.json").write_text(json.dumps({"rows": rows, "throughput": throughput}, indent=2))


if __name__ == "__main__":
    main()
