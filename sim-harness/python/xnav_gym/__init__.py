"""Gymnasium environment over xnav's sim-harness.

The observation is exactly the firmware's network input: ``depth`` float32 [1, 80, 100]
(0..1, near = 1, far/no return = 0, made by ``xnav_policy::preprocess`` from the ray-cast
z16 frame) and ``state`` float32 [6] (the paper's features, 0..1). Actions are the three
tanh-unit commands in -1..1 (forward speed, vertical speed up-positive, yaw rate); the
reward and termination are the paper's. Lockstep: no sockets, no wall clock.
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np
import gymnasium as gym

from .xnav_gym_native import NativeEnv

__all__ = ["XnavEnv", "NativeEnv"]


class XnavEnv(gym.Env):
    """One harness world per episode; the episode's seed picks world and goal.

    ``reset(seed=s)`` flies the world of seed ``s``; ``reset()`` without a seed takes
    ``seed_base, seed_base + 1, ...`` so a run never repeats a world by accident.
    """

    metadata = {"render_modes": []}

    def __init__(self, world: str = "stones", seed_base: int = 0, noise: bool = False,
                 config: dict[str, Any] | None = None, actions: int = 3,
                 hold_height_m: float = 5.0, ceiling: float | None = None) -> None:
        """``actions=2`` is the paper's real-flight network (forward speed, yaw rate): the
        controller holds ``hold_height_m`` (start and goal at that height) with the
        firmware's clamped P-controller. ``ceiling`` fails an episode above it (m)."""
        cfg: dict[str, Any] = dict(config or {})
        cfg.setdefault("world", {})
        cfg["world"] = {**cfg["world"], "kind": world}
        if actions not in (2, 3):
            raise ValueError(f"actions={actions}: the firmware flies 2 or 3 actions")
        if actions == 2:
            cfg["actions"] = [
                {"name": "v_xy", "unit": "m/s", "low": 0.0, "high": 4.0, "text_delta": 0.1},
                {"name": "yaw_rate", "unit": "rad/s", "low": -1.0471976, "high": 1.0471976,
                 "text_delta": 0.1},
            ]
            cfg["hold_height_m"] = float(hold_height_m)
            cfg["world"] = {**cfg["world"], "flight_height_m": float(hold_height_m)}
        if ceiling is not None:
            cfg["max_height_m"] = float(ceiling)
        if noise:
            cfg.setdefault("camera", {})
            cfg["camera"] = {**cfg["camera"], "noise": {**cfg["camera"].get("noise", {}), "enabled": True}}
        self._native = NativeEnv(json.dumps(cfg))
        self.config = json.loads(self._native.config_json())
        self.observation_space = gym.spaces.Dict({
            "depth": gym.spaces.Box(0.0, 1.0, (1, 80, 100), np.float32),
            "state": gym.spaces.Box(0.0, 1.0, (6,), np.float32),
        })
        self.n_actions = len(self.config["actions"])
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.n_actions,), np.float32)
        self._next_seed = int(seed_base)
        self._seed_base = int(seed_base)

    @staticmethod
    def _obs(depth: bytes, state: list[float]) -> dict[str, np.ndarray]:
        return {
            "depth": np.frombuffer(depth, dtype="<f4").reshape(1, 80, 100).copy(),
            "state": np.asarray(state, dtype=np.float32),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None:
            seed = self._next_seed
            self._next_seed += 1
        self.episode_seed = int(seed)
        d, s = self._native.reset(int(seed))
        return self._obs(d, s), {"seed": int(seed)}

    def step(self, action):
        a = np.asarray(action, dtype=np.float32).reshape(self.n_actions)
        a = np.clip(a, -1.0, 1.0)
        d, s, r, term, trunc, info = self._native.step([float(x) for x in a])
        if trunc and not term and info.get("outcome") is None:
            info["outcome"] = "timeout"
        return self._obs(d, s), float(r), bool(term), bool(trunc), info

    def reference_depth(self) -> np.ndarray:
        """The DeepSHAP reference image: flight height, no obstacle, network units [80, 100]."""
        return np.frombuffer(self._native.reference_depth(), dtype="<f4").reshape(80, 100).copy()

    def pose(self):
        """(position NED, yaw, goal NED) of the running episode."""
        return self._native.pose()

    def metrics(self) -> dict[str, Any]:
        """The harness's per-episode metrics (outcome, time, path, min obstacle distance, ...)."""
        return json.loads(self._native.metrics_json())
