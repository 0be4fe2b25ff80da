#!/usr/bin/env python3
"""Training throughput on this machine: env steps/s (alone, with the privileged expert,
with the student's forward) and supervised gradient steps/s of the paper actor (plain
torch channels-last, and fastnet.py), one torch thread. Prints one JSON line."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
sys.path.insert(0, str(HERE))
import actor as A  # noqa: E402
import dagger  # noqa: E402
import fastnet  # noqa: E402


def env_rate(env, policy, steps: int, seed: int) -> float:
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(policy(obs))
        if term or trunc:
            seed += 1
            obs, _ = env.reset(seed=seed)
    return steps / (time.perf_counter() - t0)


def grad_rate(forward, params, batch: int, steps: int) -> float:
    opt = torch.optim.Adam(params, lr=1e-3)
    g = torch.Generator().manual_seed(0)
    d = torch.rand(batch, 1, 80, 100, generator=g)
    s = torch.rand(batch, 6, generator=g)
    t = torch.rand(batch, 3, generator=g) * 2 - 1
    for k in range(steps + 1):
        if k == 1:
            t0 = time.perf_counter()
        loss = (forward(d, s) - t).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--env-steps", type=int, default=4000)
    ap.add_argument("--grad-steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(1)
    import xnav_gym

    env = xnav_gym.XnavEnv()
    rng = np.random.default_rng(0)
    expert = dagger.Expert(env)
    actor = A.Actor().eval()

    def student(obs):
        with torch.no_grad():
            return actor(torch.from_numpy(obs["depth"][None]), torch.from_numpy(obs["state"][None]))[0].numpy()

    out = {
        "env_steps_per_s_random_action": round(env_rate(env, lambda o: rng.uniform(-1, 1, 3).astype(np.float32),
                                                        args.env_steps, 5_000_000), 1),
        "env_steps_per_s_with_expert": round(env_rate(env, lambda o: expert(o["depth"], o["state"]),
                                                      args.env_steps, 5_100_000), 1),
        "env_steps_per_s_with_student_forward": round(env_rate(env, student, args.env_steps, 5_200_000), 1),
    }
    a_cl = A.Actor().to(memory_format=torch.channels_last)
    out["grad_steps_per_s_torch_channels_last"] = round(grad_rate(
        lambda d, s: a_cl(d.contiguous(memory_format=torch.channels_last), s), a_cl.parameters(),
        args.batch, args.grad_steps), 2)
    a_f = A.Actor()
    out["grad_steps_per_s_fastnet"] = round(grad_rate(lambda d, s: fastnet.actor_forward(a_f, d, s),
                                                      a_f.parameters(), args.batch, args.grad_steps), 2)
    out["batch"] = args.batch
    out["torch"] = torch.__version__
    out["threads"] = torch.get_num_threads()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
