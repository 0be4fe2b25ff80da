#!/usr/bin/env python3
"""Train the paper's navigation policy (TD3) in sim-harness and export it for xnav.

The environment is `xnav_gym` (a pyo3 module built from sim-harness with maturin): the
observation is exactly what the firmware feeds the network (80x100 depth, near = 1, and the
6 state features), the reward and termination are the paper's (eq. 3-5).

Hyper-parameters default to the paper's (DESIGN.md): 200k steps, batch 128, lr 3e-4,
gamma 0.99, tau 0.005, policy delay 2, target noise 0.2 clip 0.5, exploration sigma 0.3,
learning starts 2000, buffer 50000; evaluation every 2k steps over 10 tasks without noise.

Reproduce the shipped model: see models/README.md.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import gymnasium as gym
from stable_baselines3 import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))


class PaperCnn(BaseFeaturesExtractor):
    """The paper's CNN (3 x [conv3x3 8ch, ReLU, maxpool2 ceil], GAP) concatenated with the
    6 state features: 14 head inputs. Every nonlinearity is its own module (shap hooks them)."""

    def __init__(self, observation_space: gym.spaces.Dict):
        super().__init__(observation_space, features_dim=14)
        self.conv1 = nn.Conv2d(1, 8, 3, padding=1)
        self.relu1 = nn.ReLU()
        self.pool1 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv2 = nn.Conv2d(8, 8, 3, padding=1)
        self.relu2 = nn.ReLU()
        self.pool2 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.conv3 = nn.Conv2d(8, 8, 3, padding=1)
        self.relu3 = nn.ReLU()
        self.pool3 = nn.MaxPool2d(2, 2, ceil_mode=True)
        self.gap = nn.AdaptiveAvgPool2d(1)

    def forward(self, obs):
        x = obs["depth"]
        x = self.pool1(self.relu1(self.conv1(x)))
        x = self.pool2(self.relu2(self.conv2(x)))
        x = self.pool3(self.relu3(self.conv3(x)))
        x = self.gap(x).flatten(1)
        return torch.cat([x, obs["state"]], dim=1)


class EvalCallback(BaseCallback):
    """The paper's protocol: every `every` steps, fly `tasks` fixed tasks without action
    noise; log mean episode reward and success rate (Fig. 3) to CSV."""

    def __init__(self, make_env, every: int, tasks: int, seed: int, csv_path: Path, best_path: Path):
        super().__init__()
        self.make_env = make_env
        self.every = every
        self.tasks = tasks
        self.seed = seed
        self.csv_path = csv_path
        self.best_path = best_path
        self.best = -1.0
        self.t0 = time.time()
        self.train_rewards: list[float] = []
        with open(csv_path, "w", newline="") as f:
            csv.writer(f).writerow(["step", "wall_s", "eval_reward", "eval_success", "eval_crash", "train_reward_mean"])

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.train_rewards.append(float(info["episode"]["r"]))
        if self.num_timesteps % self.every != 0:
            return True
        env = self.make_env()
        rewards, succ, crash = [], 0, 0
        for k in range(self.tasks):
            obs, _ = env.reset(seed=self.seed + k)
            done, total = False, 0.0
            while not done:
                act, _ = self.model.predict(obs, deterministic=True)
                obs, r, term, trunc, info = env.step(act)
                total += r
                done = term or trunc
            rewards.append(total)
            succ += info.get("outcome") == "success"
            crash += info.get("outcome") == "crash"
        sr = succ / self.tasks
        tr = float(np.mean(self.train_rewards[-20:])) if self.train_rewards else float("nan")
        with open(self.csv_path, "a", newline="") as f:
            csv.writer(f).writerow([self.num_timesteps, round(time.time() - self.t0, 1), float(np.mean(rewards)), sr, crash / self.tasks, tr])
        print(f"[eval] step {self.num_timesteps}: reward {np.mean(rewards):.2f} success {sr:.0%} crash {crash / self.tasks:.0%} "
              f"({(time.time() - self.t0) / 60:.1f} min)", flush=True)
        if sr >= self.best:
            self.best = sr
            self.model.save(self.best_path)
        return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--world", default="stones")
    ap.add_argument("--out", type=Path, default=HERE / "runs" / "td3")
    ap.add_argument("--eval-every", type=int, default=2000)
    ap.add_argument("--eval-tasks", type=int, default=10)
    ap.add_argument("--train-freq", type=int, default=1, help="env steps per gradient phase (paper: 1)")
    ap.add_argument("--gradient-steps", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--noise-domain-rand", action="store_true", help="randomise camera noise per episode")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)

    import xnav_gym  # built by maturin from sim-harness/python

    def make_env(seed_base=0):
        return xnav_gym.XnavEnv(world=args.world, seed_base=seed_base, noise=args.noise_domain_rand)

    env = gym.wrappers.RecordEpisodeStatistics(make_env(seed_base=args.seed * 1_000_000))
    n_act = env.action_space.shape[0]
    model = TD3(
        "MultiInputPolicy",
        env,
        learning_rate=3e-4,
        buffer_size=50_000,
        learning_starts=2000,
        batch_size=128,
        tau=0.005,
        gamma=0.99,
        train_freq=args.train_freq,
        gradient_steps=args.gradient_steps,
        action_noise=NormalActionNoise(np.zeros(n_act), 0.3 * np.ones(n_act)),
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        policy_kwargs=dict(
            features_extractor_class=PaperCnn,
            net_arch=dict(pi=[64, 32], qf=[64, 32]),
            activation_fn=nn.ReLU,
            share_features_extractor=False,
        ),
        seed=args.seed,
        verbose=0,
        device="cpu",
    )
    cb = EvalCallback(lambda: make_env(seed_base=900_000_000), args.eval_every, args.eval_tasks, 0,
                      args.out / "progress.csv", args.out / "best_model")
    t0 = time.time()
    model.learn(total_timesteps=args.steps, callback=cb, progress_bar=True)
    wall = time.time() - t0
    model.save(args.out / "final_model")
    summary = {"steps": args.steps, "wall_s": round(wall, 1), "steps_per_s": round(args.steps / wall, 1),
               "best_eval_success": cb.best, "seed": args.seed, "world": args.world,
               "train_freq": args.train_freq, "gradient_steps": args.gradient_steps}
    (args.out / "train_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
