#!/usr/bin/env python3
"""Stage 2: TD3 (Fujimoto et al. 2018) fine-tune of a DAgger actor with the CNN frozen.

The paper trains the whole actor with TD3; here the CNN from DAgger is frozen and TD3 runs
over the 14 head features (8 CNN features from the frozen CNN + the 6 state features),
which makes a gradient step cost ~1-2 ms instead of ~1 s (models/README.md). The actor
head (14 -> 64 -> 32 -> A, tanh) starts from the DAgger head; the two critics are small
MLPs (14 + A -> 256 -> 256 -> 1). The reward is the env's (the paper's eq. 3-5).

Hyper-parameters (paper): gamma 0.99, Adam lr 3e-4 (actor and critics), batch 128,
tau 0.005, policy delay 2, target policy noise 0.2 clipped at 0.5, exploration noise
``--sigma`` (paper 0.3; a fine-tune may lower it, say so). The first ``--learning-starts``
env steps only fill the buffer (the DAgger actor + exploration noise flies); then critics
are updated every env step; the actor only after ``--critic-warmup`` env steps.
Validation (deterministic, the full actor) every ``--val-every`` env steps on held-out
seeds; ``curve.csv`` / ``curve.png``; the head with the best validation score is saved
as ``actor_best.pt`` (a full actor state_dict: frozen CNN + head).
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

import navlib as N
from navlib import A

HERE = Path(__file__).resolve().parent


class Critic(nn.Module):
    def __init__(self, n_in: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

    def forward(self, x, a):
        return self.net(torch.cat([x, a], dim=1))


class Replay:
    def __init__(self, cap: int, n_x: int, n_a: int):
        self.x = np.zeros((cap, n_x), np.float32)
        self.a = np.zeros((cap, n_a), np.float32)
        self.r = np.zeros((cap, 1), np.float32)
        self.x2 = np.zeros((cap, n_x), np.float32)
        self.d = np.zeros((cap, 1), np.float32)
        self.n = 0
        self.i = 0
        self.cap = cap

    def add(self, x, a, r, x2, d):
        self.x[self.i], self.a[self.i], self.r[self.i], self.x2[self.i], self.d[self.i] = x, a, r, x2, d
        self.i = (self.i + 1) % self.cap
        self.n = min(self.n + 1, self.cap)

    def sample(self, g, batch):
        idx = g.integers(0, self.n, batch)
        return (torch.from_numpy(self.x[idx]), torch.from_numpy(self.a[idx]), torch.from_numpy(self.r[idx]),
                torch.from_numpy(self.x2[idx]), torch.from_numpy(self.d[idx]))


def features(actor, obs) -> np.ndarray:
    with torch.no_grad():
        return actor.head_features(torch.from_numpy(obs["depth"][None]), torch.from_numpy(obs["state"][None]))[0].numpy()


def plot(rows, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["env_steps"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].plot(x, [r["val_reward"] for r in rows], "o-")
    ax[0].set_xlabel("TD3 environment steps")
    ax[0].set_ylabel("mean validation episode reward")
    ax[1].plot(x, [100 * r["val_success"] for r in rows], "o-", label="success")
    ax[1].plot(x, [100 * r["val_crash"] for r in rows], "x-", label="crash")
    ax[1].plot(x, [100 * r["val_timeout"] for r in rows], "^-", label="timeout")
    ax[1].set_ylim(-3, 103)
    ax[1].set_xlabel("TD3 environment steps")
    ax[1].set_ylabel("% of validation episodes")
    ax[1].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", choices=["trees", "stones4"], required=True)
    ap.add_argument("--init", type=Path, required=True, help="DAgger actor state_dict")
    ap.add_argument("--steps", type=int, default=200_000, help="TD3 env steps")
    ap.add_argument("--learning-starts", type=int, default=2000)
    ap.add_argument("--critic-warmup", type=int, default=10_000, help="env steps before the first actor update")
    ap.add_argument("--sigma", type=float, default=0.3, help="exploration noise (tanh units)")
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--actor-lr", type=float, default=None, help="actor lr (default --lr, the paper's 3e-4)")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--tau", type=float, default=0.005)
    ap.add_argument("--policy-delay", type=int, default=2)
    ap.add_argument("--target-noise", type=float, default=0.2)
    ap.add_argument("--noise-clip", type=float, default=0.5)
    ap.add_argument("--buffer", type=int, default=300_000)
    ap.add_argument("--val-every", type=int, default=10_000)
    ap.add_argument("--val-episodes", type=int, default=30)
    ap.add_argument("--train-seed0", type=int, default=3_500_000)
    ap.add_argument("--val-seed0", type=int, default=2_950_000)
    ap.add_argument("--bc-weight", type=float, default=0.0,
                    help="TD3+BC-style anchor: actor loss -lambda Q/mean|Q| + this * |pi(x) - pi_start(x)|^2 "
                         "(0: plain TD3, the paper's)")
    ap.add_argument("--bc-alpha", type=float, default=2.5, help="TD3+BC's alpha (lambda = alpha / mean|Q|)")
    ap.add_argument("--terminal-penalty", type=float, default=None,
                    help="reward of a crash or out-of-area step (the paper: the continuous part; its text "
                         "'punish for collision' motivates e.g. -10, mirroring the +10 of success)")
    ap.add_argument("--max-wall-s", type=float, default=0.0, help="stop (with a last validation) after this wall time")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    g = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    logf = open(args.out / "log.txt", "a")

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    root = HERE.parent.parent
    head_commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=root).stdout.strip()
    log(f"start {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} args {json.dumps({k: str(v) for k, v in vars(args).items()})}")
    log(f"commit {head_commit}")

    wa = N.world_args(args.task)
    rw = None if args.terminal_penalty is None else {"crash": args.terminal_penalty, "out_of_area": args.terminal_penalty}
    env = N.NavEnv(**wa, reward=rw)
    env_val = N.NavEnv(**wa)  # validation must not disturb the running training episode
    n_act = wa["actions"]
    actor = A.Actor(n_act)
    actor.load_state_dict(torch.load(args.init))
    actor.eval()
    for p in actor.cnn.parameters():
        p.requires_grad_(False)
    pi = actor.head  # trained in place (the CNN is frozen)
    pi_t = copy.deepcopy(pi)
    pi_start = copy.deepcopy(pi)  # the anchor of --bc-weight
    for p in pi_start.parameters():
        p.requires_grad_(False)
    n_x = A.HEAD_INPUTS
    q1, q2 = Critic(n_x + n_act), Critic(n_x + n_act)
    q1_t, q2_t = copy.deepcopy(q1), copy.deepcopy(q2)
    opt_pi = torch.optim.Adam(pi.parameters(), lr=args.actor_lr or args.lr)
    opt_q = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=args.lr)
    rb = Replay(args.buffer, n_x, n_act)
    val_seeds = [args.val_seed0 + k for k in range(args.val_episodes)]

    def soft(net, tgt):
        with torch.no_grad():
            for p, pt in zip(net.parameters(), tgt.parameters()):
                pt.mul_(1.0 - args.tau).add_(p, alpha=args.tau)

    rows = []
    best = None

    def validate(t):
        nonlocal best
        t0 = time.time()
        v = N.evaluate(env_val, actor, val_seeds)
        row = {"env_steps": t, "val_success": v["success"], "val_crash": v["crash"], "val_timeout": v["timeout"],
               "val_out_of_area": v["out_of_area"], "val_reward": v["reward"],
               "val_min_obstacle_m": v["min_obstacle_m"], "val_s": round(time.time() - t0, 1)}
        rows.append(row)
        log("val " + json.dumps(row))
        score = (v["success"] - v["crash"], v["reward"])
        torch.save(actor.state_dict(), args.out / f"actor_{t}.pt")
        if best is None or score > best[0]:
            best = (score, t)
            torch.save(actor.state_dict(), args.out / "actor_best.pt")
        with open(args.out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        plot(rows, args.out / "curve.png", f"TD3 fine-tune (frozen CNN), {args.task}, sigma {args.sigma}")
        return time.time() - t0

    val_time = validate(0)
    t_start = time.time()
    seed = args.train_seed0
    obs, _ = env.reset(seed)
    x = features(actor, obs)
    ep_ret, ep_n, outs = 0.0, 0, []
    q_steps = pi_steps = 0
    t_env = t_grad = 0.0
    last_q = last_pi = float("nan")
    for t in range(1, args.steps + 1):
        t0 = time.time()
        with torch.no_grad():
            a = pi(torch.from_numpy(x[None]))[0].numpy()
        a = np.clip(a + g.normal(0.0, args.sigma, n_act).astype(np.float32), -1.0, 1.0)
        obs, r, term, trunc, info = env.step(a)
        x2 = features(actor, obs)
        rb.add(x, a, r, x2, float(term))
        ep_ret += r
        x = x2
        if term or trunc:
            outs.append(info.get("outcome") or "timeout")
            ep_n += 1
            seed += 1
            obs, _ = env.reset(seed)
            x = features(actor, obs)
            ep_ret = 0.0
        t_env += time.time() - t0

        if t >= args.learning_starts:
            t0 = time.time()
            xb, ab, rbt, x2b, db = rb.sample(g, args.batch)
            with torch.no_grad():
                noise = (torch.randn_like(ab) * args.target_noise).clamp(-args.noise_clip, args.noise_clip)
                a2 = (pi_t(x2b) + noise).clamp(-1.0, 1.0)
                y = rbt + args.gamma * (1.0 - db) * torch.min(q1_t(x2b, a2), q2_t(x2b, a2))
            lq = (q1(xb, ab) - y).pow(2).mean() + (q2(xb, ab) - y).pow(2).mean()
            opt_q.zero_grad()
            lq.backward()
            opt_q.step()
            q_steps += 1
            last_q = lq.item()
            if t >= args.critic_warmup and t % args.policy_delay == 0:
                a_pi = pi(xb)
                q_pi = q1(xb, a_pi)
                if args.bc_weight > 0.0:
                    # TD3+BC (Fujimoto & Gu 2021) with the starting actor as the behaviour:
                    # the Q term normalised by its scale, the anchor keeps the fine-tune near it
                    lam = args.bc_alpha / q_pi.abs().mean().detach().clamp_min(1e-6)
                    with torch.no_grad():
                        a_ref = pi_start(xb)
                    lp = -lam * q_pi.mean() + args.bc_weight * (a_pi - a_ref).pow(2).mean()
                else:
                    lp = -q_pi.mean()
                opt_pi.zero_grad()
                lp.backward()
                opt_pi.step()
                pi_steps += 1
                last_pi = lp.item()
                soft(pi, pi_t)
            soft(q1, q1_t)
            soft(q2, q2_t)
            t_grad += time.time() - t0

        if t % 2000 == 0:
            recent = outs[-50:]
            log(f"t {t} episodes {ep_n} recent50 success {recent.count('success')} crash {recent.count('crash')} "
                f"q_loss {last_q:.4f} pi_loss {last_pi:.4f} wall {time.time() - t_start:.0f} s "
                f"env {t / max(t_env, 1e-9):.0f} steps/s grad {q_steps / max(t_grad, 1e-9):.0f} q-steps/s")
        if t % args.val_every == 0:
            val_time += validate(t)
        elif args.max_wall_s and time.time() - t_start > args.max_wall_s:
            val_time += validate(t)
            log(f"stopped at the wall-time limit after {t} env steps")
            break
    steps_done = t

    wall = time.time() - t_start
    thr = {"wall_s": round(wall, 1), "env_steps": steps_done, "episodes": ep_n,
           "env_steps_per_s_incl_cnn": round(steps_done / t_env, 1),
           "critic_steps": q_steps, "actor_steps": pi_steps,
           "grad_steps_per_s": round(q_steps / max(t_grad, 1e-9), 1),
           "overall_env_steps_per_s": round(steps_done / (wall - (val_time - rows[0]["val_s"])), 1),
           "validation_s": round(val_time, 1), "best_env_steps": best[1]}
    log("throughput " + json.dumps(thr))
    (args.out / "summary.json").write_text(json.dumps({"rows": rows, "throughput": thr}, indent=2))


if __name__ == "__main__":
    main()
