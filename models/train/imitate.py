#!/usr/bin/env python3
"""Learning from demonstration for the paper actor: a depth-reactive expert flies the
harness, the actor is fitted to it (behaviour cloning), then DAgger rounds let the actor
fly and the expert relabel what it saw. The result seeds TD3 (train_td3.py --init) or
ships on its own; either way `sim-harness eval` (the Rust policy code) is the judge.

Why: on this 2-core machine one TD3 gradient step of the paper's network at batch 128
costs ~1 s in PyTorch (measured, see models/README.md), so the paper's 200k-step TD3 run
would take days; the paper's authors use demonstrations to speed training up too
(He et al. 2020, "deep reinforcement learning ... learning from demonstration").

The expert sees only what the network sees (the 80x100 depth input and the six state
features), so what it does is a function the actor can represent: the actor's global
average pool cannot tell left from right, so the expert's avoidance turn depends on the
goal side, not on where in the image the obstacle is.
"""
from __future__ import annotations

import argparse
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
import actor as A  # noqa: E402

YAW_MAX = 60.0 * math.pi / 180.0


class Expert:
    """Goal seeking with obstacle-reactive slowing and a committed avoidance turn.

    Privileged ranging (the harness's `lidar`: rays at flight height and 0.8 m below, over
    +-40 deg) tells it how clear the way ahead is; what it does with that is what the
    actor can represent from depth: slow down when something is near ahead, and turn to
    the goal side until the way is clear (the actor's global average pool cannot tell
    left from right, so the turn direction must come from the goal angle).
    """

    OFFSETS = np.radians(np.arange(-40, 41, 5)).astype(np.float32)

    def __init__(self, env):
        self.env = env
        self.turn_dir = 0.0

    def reset(self) -> None:
        self.turn_dir = 0.0

    def __call__(self, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
        offs = [float(a) for a in self.OFFSETS]
        r0 = np.array(self.env._native.lidar(offs, 0.0, 20.0))
        r1 = np.array(self.env._native.lidar(offs, 0.8, 20.0))
        rng = np.minimum(r0, r1)
        # corridor ahead: clearance needed grows toward the nose (1.5 m half-width)
        lateral = np.abs(np.sin(self.OFFSETS)) * rng
        blocking = (lateral < 1.3) & (np.abs(self.OFFSETS) < np.radians(21))
        d_ahead = float(rng[blocking].min()) if blocking.any() else 20.0
        d_side = float(rng.min())
        xi = (float(state[2]) - 0.5) * 2.0 * math.pi
        dz = (float(state[1]) - 0.5) * 10.0

        v = 4.0 * float(np.clip((d_ahead - 2.0) / 6.0, 0.0, 1.0))
        r = float(np.clip(1.2 * xi, -YAW_MAX, YAW_MAX))
        v *= float(np.clip(1.0 - abs(xi) / 1.2, 0.1, 1.0))
        yaw_rate = (float(state[5]) - 0.5) * 2.0 * YAW_MAX
        if d_ahead < 7.0:
            # keep turning the way we already turn (the yaw-rate feature is the memory a
            # memoryless actor has), else toward the goal side
            if abs(yaw_rate) > 0.25:
                turn = 1.0 if yaw_rate > 0 else -1.0
            else:
                turn = 1.0 if xi >= 0.0 else -1.0
            gain = float(np.clip((7.0 - d_ahead) / 3.0, 0.6, 1.0))
            r = turn * YAW_MAX * gain
            v = max(v, 0.5) if d_ahead > 2.5 else 0.0
        if d_side < 1.6:
            v = min(v, 0.5)
        elif d_ahead < 10.0:
            r *= 0.3  # just cleared: pass the obstacle before turning back to the goal
        vz = float(np.clip(-0.8 * dz, -1.0, 1.0))
        return np.array([v / 2.0 - 1.0, vz, r / YAW_MAX], dtype=np.float32).clip(-1.0, 1.0)


def rollout(env, expert, seed, actor=None, beta=1.0, rng=None, data=None):
    """Fly one episode; the expert labels every observation; with probability 1-beta the
    actor's action is flown instead (DAgger). Returns the outcome."""
    obs, _ = env.reset(seed=seed)
    expert.reset()
    done, info = False, {}
    while not done:
        a_exp = expert(obs["depth"], obs["state"])
        if data is not None:
            data["depth"].append(obs["depth"].astype(np.float16))
            data["state"].append(obs["state"])
            data["action"].append(a_exp)
        a = a_exp
        if actor is not None and (rng.random() >= beta):
            with torch.no_grad():
                a = actor(torch.from_numpy(obs["depth"][None]), torch.from_numpy(obs["state"][None]))[0].numpy()
        obs, r, term, trunc, info = env.step(a)
        done = term or trunc
    return info.get("outcome") or "timeout"


def fit(actor, data, steps, batch, lr, log):
    depth = torch.from_numpy(np.stack(data["depth"]).astype(np.float32))
    state = torch.from_numpy(np.stack(data["state"]))
    target = torch.from_numpy(np.stack(data["action"])).clamp(-0.97, 0.97)
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    n = depth.shape[0]
    g = torch.Generator().manual_seed(0)
    t0 = time.time()
    for k in range(steps):
        idx = torch.randint(0, n, (batch,), generator=g)
        loss = (actor(depth[idx], state[idx]) - target[idx]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if k % 100 == 0 or k == steps - 1:
            log(f"  fit step {k}/{steps} loss {loss.item():.4f} ({time.time() - t0:.0f} s)")
    return float(loss.item())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--world", default="stones")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--demo-episodes", type=int, default=40)
    ap.add_argument("--dagger-rounds", type=int, default=2)
    ap.add_argument("--dagger-episodes", type=int, default=20)
    ap.add_argument("--fit-steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--expert-only", action="store_true", help="just measure the expert")
    ap.add_argument("--out", type=Path, default=HERE / "runs" / "imitate")
    ap.add_argument("--export", type=Path, default=None, help="ONNX path to write")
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
    seed0 = args.seed * 1_000_000  # training worlds; evaluation uses seeds < 1e6

    if args.expert_only:
        outs = [rollout(env, expert, seed0 + k) for k in range(args.demo_episodes)]
        log(json.dumps({"expert": {o: outs.count(o) for o in set(outs)}, "episodes": len(outs)}))
        return

    data = {"depth": [], "state": [], "action": []}
    t0 = time.time()
    outs = [rollout(env, expert, seed0 + k, data=data) for k in range(args.demo_episodes)]
    log(f"demos: {len(data['action'])} samples, expert outcomes { {o: outs.count(o) for o in set(outs)} } "
        f"({time.time() - t0:.0f} s)")
    actor = A.Actor()
    gen = torch.Generator().manual_seed(args.seed)
    A.he_init(actor, gen)
    history = []
    next_seed = seed0 + args.demo_episodes
    for rnd in range(args.dagger_rounds + 1):
        loss = fit(actor, data, args.fit_steps, args.batch, args.lr, log)
        if rnd == args.dagger_rounds:
            break
        beta = 0.5 ** (rnd + 1)
        outs = []
        for k in range(args.dagger_episodes):
            outs.append(rollout(env, expert, next_seed, actor=actor, beta=beta, rng=rng, data=data))
            next_seed += 1
        summary = {o: outs.count(o) for o in set(outs)}
        history.append({"round": rnd, "loss": loss, "beta": beta, "outcomes": summary, "samples": len(data["action"])})
        log(f"dagger round {rnd}: beta {beta} outcomes {summary}, samples {len(data['action'])}")
    torch.save(actor.state_dict(), args.out / "actor.pt")
    if args.export:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
        meta = A.make_meta(ref.reshape(-1).tolist(), provenance={
            "trainer": "models/train/imitate.py (expert demonstrations + DAgger)",
            "world": args.world, "seed": args.seed, "demo_episodes": args.demo_episodes,
            "dagger_rounds": args.dagger_rounds, "fit_steps": args.fit_steps,
            "training_commit": commit, "date": time.strftime("%Y-%m-%d"),
            "wall_s": round(time.time() - t0, 1), "history": history,
        })
        A.export_onnx(actor, str(args.export), "legacy", meta)
        log(f"exported {args.export}")


if __name__ == "__main__":
    main()
