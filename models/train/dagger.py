#!/usr/bin/env python3
"""Train the paper actor by DAgger from a privileged expert, and export it for xnav.

Why this and not the paper's TD3: on this 2-core VM one TD3 gradient step of the paper's
network at batch 128 costs ~0.4-1 s in PyTorch, so 200k TD3 steps would take days. DAgger
needs only supervised steps (~1 ms a sample here), and few of them.

Why a *privileged* expert (unlike `imitate.py`, whose expert saw only the network input):
the expert may use everything the harness knows (true pose, goal, `lidar` ray casts), as
long as what it *does* is something the student can do from its own input. The student's
global average pool cannot tell left from right, so the expert does not steer around
rocks: it flies *over* them. The world says that works: rocks are 0.45..7 m tall (sizes
0.5..3 m, skewed small), only ~1 % reach above 5 m, the ceiling is 12 m, and the vertical
speed is one of the paper's three actions (the paper's own explanations say "slow down,
climb"). So the expert

* turns toward the goal (yaw rate from the angle to the goal),
* climbs to a cruise height above the goal height (from d_z, a state feature; the
  d_z feature saturates at +5 m, so cruise is +4.8 m) and holds it,
* flies slowly while still low (a climb-out), fast when high and heading to the goal,
* descends on a glide path as the goal nears (from d_xy, a state feature) and slows so
  the 1 m/s vertical limit can follow it,
* and, privileged: when a ray cast says a rock is close ahead at its height or just
  below, it slows and climbs. The student can learn this from depth: near pixels (large
  values) raise the CNN's average activations whatever their side.

DAgger (Ross et al. 2011): round 0 flies the expert; each later round flies a mix
(the student's action with probability 1 - beta) and the expert labels every visited
observation; the student is refitted on the aggregate. A validation flight of the student
alone on held-out seeds after each fit gives the training curve. The final judge is
`sim-harness eval` (the Rust policy code) on seeds never used here (training seeds are
>= 10^6 * seed; the eval report uses 100000..100099).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
sys.path.insert(0, str(HERE))
import actor as A  # noqa: E402

YAW_MAX = 60.0 * math.pi / 180.0
V_MAX = 4.0


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Expert:
    """The privileged expert (module doc). Returns tanh-unit actions [v_xy, v_z, yaw]."""

    #: cruise height above the goal (m); the d_z state feature saturates at +5 m
    cruise_dz = 4.8
    #: glide slope of the descent (m of height per m of horizontal distance)
    glide = 0.7
    #: horizontal distance at which the glide path reaches the goal height (m)
    glide_end_m = 1.5
    OFFSETS = np.radians(np.arange(-30, 31, 5)).astype(np.float32).tolist()

    def __init__(self, env):
        self.env = env

    def reset(self) -> None:
        pass

    def ahead_m(self) -> float:
        """Nearest rock in a 1.6 m half-width corridor ahead, at flight height, 0.7 m and
        1.4 m below (m, 20 = nothing)."""
        off = np.asarray(self.OFFSETS)
        best = 20.0
        for dz in (0.0, 0.7, 1.4):
            rng = np.asarray(self.env._native.lidar(self.OFFSETS, dz, 20.0))
            lateral = np.abs(np.sin(off)) * rng
            hit = (lateral < 1.6) & (rng < 20.0)
            if hit.any():
                best = min(best, float(rng[hit].min()))
        return best

    def __call__(self, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
        pos, yaw, goal = self.env.pose()
        dn, de = goal[0] - pos[0], goal[1] - pos[1]
        dxy = math.hypot(dn, de)
        dz = (-pos[2]) - (-goal[2])  # height above the goal (m)
        xi = wrap_pi(math.atan2(de, dn) - yaw)  # + = goal to the right

        target_dz = float(np.clip(self.glide * (dxy - self.glide_end_m), 0.0, self.cruise_dz))
        vz = float(np.clip(1.5 * (target_dz - dz), -1.0, 1.0))

        v = V_MAX * float(np.clip(1.0 - abs(xi) / 0.8, 0.0, 1.0))
        low = target_dz - dz  # still below the cruise/glide height
        if low > 0.5:
            v = min(v, max(0.6, V_MAX - 1.2 * (low - 0.5)))
        if dxy < 14.0:  # the glide: the vertical limit (1 m/s) must follow
            v = min(v, 0.9 / self.glide + 0.15 * dxy)
        if dxy < 4.0:
            v = min(v, 0.4 + 0.4 * dxy)
        yaw_rate = float(np.clip(1.5 * xi, -YAW_MAX, YAW_MAX))

        d = self.ahead_m()
        if d < 8.0:
            v = min(v, V_MAX * float(np.clip((d - 2.5) / 5.5, 0.0, 1.0)))
            vz = 1.0
        return np.array([v / (V_MAX / 2.0) - 1.0, vz, yaw_rate / YAW_MAX], dtype=np.float32).clip(-1.0, 1.0)


class Buffer:
    """Aggregated DAgger data: depth as float16 (16 kB a sample), state, expert action."""

    def __init__(self, cap: int):
        self.depth = np.zeros((cap, 1, 80, 100), dtype=np.float16)
        self.state = np.zeros((cap, 6), dtype=np.float32)
        self.action = np.zeros((cap, 3), dtype=np.float32)
        self.n = 0
        self.seen = 0
        self.cap = cap
        self.rng = np.random.default_rng(12345)

    def add(self, depth, state, action) -> None:
        # reservoir sampling once full: every visited observation has the same chance
        self.seen += 1
        if self.n < self.cap:
            i = self.n
            self.n += 1
        else:
            i = int(self.rng.integers(0, self.seen))
            if i >= self.cap:
                return
        self.depth[i] = depth
        self.state[i] = state
        self.action[i] = action


def rollout(env, expert, seed, actor=None, beta=1.0, rng=None, buf=None):
    """One episode. The expert labels every observation (into `buf`); with probability
    1 - beta the student's action is flown instead of the expert's."""
    obs, _ = env.reset(seed=seed)
    expert.reset()
    done, info, total, steps = False, {}, 0.0, 0
    while not done:
        a = None
        if buf is not None or actor is None or beta > 0.0:
            a_exp = expert(obs["depth"], obs["state"])
            if buf is not None:
                buf.add(obs["depth"], obs["state"], a_exp)
            a = a_exp
        if actor is not None and (beta <= 0.0 or rng.random() >= beta):
            with torch.no_grad():
                a = actor(torch.from_numpy(obs["depth"][None]), torch.from_numpy(obs["state"][None]))[0].numpy()
        obs, r, term, trunc, info = env.step(a)
        total += r
        steps += 1
        done = term or trunc
    return {"outcome": info.get("outcome") or "timeout", "reward": round(total, 2), "steps": steps}


def fit(actor, buf, steps, batch, lr, log):
    """Adam on the mean squared error to the expert's actions (targets clipped to
    +-0.97 so saturated commands do not push the tanh into its flat tails).

    The plain `Actor` in channels-last memory format: with torch 2.x on this VM it is ~5x
    faster per sample than `fastnet.py`'s unfold + matmul (measured: 0.13 s vs 0.68 s a
    step at batch 128, one thread), so `fastnet` is not used here."""
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.1)
    g = np.random.default_rng(0)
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
        if k % 500 == 0 or k == steps - 1:
            log(f"  fit {k}/{steps} loss {run:.4f} ({time.time() - t0:.0f} s)")
    return run, time.time() - t0


def validate(env, expert, actor, seeds):
    res = [rollout(env, expert, s, actor=actor, beta=0.0) for s in seeds]
    outs = [r["outcome"] for r in res]
    n = len(res)
    return {
        "success": outs.count("success") / n,
        "crash": outs.count("crash") / n,
        "timeout": outs.count("timeout") / n,
        "out_of_area": outs.count("out_of_area") / n,
        "reward": float(np.mean([r["reward"] for r in res])),
        "steps": sum(r["steps"] for r in res),
    }


def plot_curve(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["env_steps"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].plot(x, [r["val_reward"] for r in rows], "o-", label="student (validation)")
    ax[0].plot(x, [r["round_reward"] for r in rows], "s--", label="flown in the round (DAgger mix)")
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
    fig.suptitle("xnav actor: DAgger from a privileged expert (stones world, Python validation)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="stones")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=6, help="DAgger rounds after the expert round")
    ap.add_argument("--episodes", type=int, default=30, help="episodes per round")
    ap.add_argument("--fit-steps", type=int, default=1500, help="gradient steps per round")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--buffer", type=int, default=80_000)
    ap.add_argument("--val-episodes", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=HERE / "runs" / "dagger")
    ap.add_argument("--curve", type=Path, default=HERE / "curve.png")
    ap.add_argument("--export", type=Path, default=None, help="ONNX path to write")
    ap.add_argument("--init", type=Path, default=None, help="start from this actor.pt")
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

    import xnav_gym

    env = xnav_gym.XnavEnv(world=args.world)
    ref = env.reference_depth()
    expert = Expert(env)
    seed0 = args.seed * 1_000_000  # training worlds
    val_seeds = [seed0 + 900_000 + k for k in range(args.val_episodes)]  # held out from training
    buf = Buffer(args.buffer)
    actor = A.Actor()
    A.he_init(actor, torch.Generator().manual_seed(args.seed))
    if args.init:
        actor.load_state_dict(torch.load(args.init))
    actor = actor.to(memory_format=torch.channels_last)
    log(f"start {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} args {vars(args)}")
    root = HERE.parent.parent
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=root).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "models/train", "models/tools", "sim-harness"],
                           capture_output=True, text=True, cwd=root).stdout.strip()
    log(f"commit {head}{'-dirty' if dirty else ''}")

    t_start = time.time()
    rows = []
    next_seed = seed0
    env_steps = 0
    env_time = fit_time = val_time = 0.0
    grad_steps = 0
    best = None
    for rnd in range(args.rounds + 1):
        beta = 1.0 if rnd == 0 else (0.5 ** rnd if rnd < 3 else 0.0)
        t0 = time.time()
        res = []
        for _ in range(args.episodes):
            res.append(rollout(env, expert, next_seed, actor=actor if rnd else None, beta=beta, rng=rng, buf=buf))
            next_seed += 1
        dt = time.time() - t0
        env_time += dt
        steps = sum(r["steps"] for r in res)
        env_steps += steps
        outs = [r["outcome"] for r in res]
        log(f"round {rnd} beta {beta:.3f}: flown {dict((o, outs.count(o)) for o in sorted(set(outs)))} "
            f"{steps} steps in {dt:.0f} s ({steps / dt:.0f} steps/s incl. expert+student), buffer {buf.n}/{buf.seen}")
        loss, ft = fit(actor, buf, args.fit_steps, args.batch, args.lr, log)
        fit_time += ft
        grad_steps += args.fit_steps
        t0 = time.time()
        val = validate(env, expert, actor, val_seeds)
        val_time += time.time() - t0
        row = {"round": rnd, "beta": beta, "env_steps": env_steps, "samples": buf.n, "grad_steps": grad_steps,
               "loss": round(loss, 5), "round_reward": float(np.mean([r["reward"] for r in res])),
               "round_success": outs.count("success") / len(outs),
               "val_success": val["success"], "val_crash": val["crash"], "val_timeout": val["timeout"],
               "val_out_of_area": val["out_of_area"], "val_reward": round(val["reward"], 2),
               "wall_s": round(time.time() - t_start, 1)}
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
        plot_curve(rows, args.curve)

    wall = time.time() - t_start
    throughput = {
        "wall_s": round(wall, 1), "env_steps": env_steps,
        "rollout_steps_per_s": round(env_steps / env_time, 1),
        "grad_steps": grad_steps, "grad_steps_per_s": round(grad_steps / fit_time, 2), "batch": args.batch,
        "validation_s": round(val_time, 1), "best_round": best[1],
    }
    log("throughput " + json.dumps(throughput))
    (args.out / "summary.json").write_text(json.dumps({"rows": rows, "throughput": throughput}, indent=2))
    if args.export:
        import export_actor

        info = export_actor.export(args.out / "actor.pt", args.export, args.world, args.out,
                                   {"selected_round": best[1], "selection": "Python validation (dagger.py)"})
        log(f"exported {json.dumps(info)}")


if __name__ == "__main__":
    main()
