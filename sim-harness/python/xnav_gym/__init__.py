"""Gymnasium environment over xnav's sim-harness.

The observation is exactly the firmware's network input: ``depth`` float32 [1, 80, 100]
(0..1, near = 1, far/no return = 0, made by ``xnav_policy::preprocess`` from the ray-cast
z16 frame) and ``state`` float32 [6] (the paper's features, 0..1). Actions are the three
tanh-unit commands in -1..1 (forward speed, vertical speed up-positive, yaw rate); the
reward and termination are the paper's. Lockstep: no sockets, no wall clock.

Registered ids (importing this package registers them)::

    gymnasium.make("xnav/Stones-v0")                      # the paper's rock field
    gymnasium.make("xnav/Trees-v0", ceiling=6.0)          # forest, fail above 6 m
    gymnasium.make("xnav/Stones-v0", actions="height_hold", hold_height_m=5.0)
    gymnasium.make("xnav_gym:xnav/Trees-v0")              # imports the package itself

``render_mode="rgb_array"`` renders the network's depth input next to the top-down view
(one uint8 array, 400 x 900 x 3). The env holds no thread-bound state, so vector envs
(``gymnasium.vector.AsyncVectorEnv``, stable-baselines3's ``SubprocVecEnv``) work.
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np
import gymnasium as gym

from xnav._native import NativeEnv
from .policy import Policy

__all__ = ["XnavEnv", "NativeEnv", "ENV_IDS", "Policy"]

#: The registered ids and the world each flies.
ENV_IDS = {"xnav/Stones-v0": "stones", "xnav/Trees-v0": "trees"}

#: ``actions=`` may name the model kind instead of its output count.
ACTION_KINDS = {"full": 3, "height_hold": 2}


class XnavEnv(gym.Env):
    """One harness world per episode; the episode's seed picks world and goal.

    ``reset(seed=s)`` flies the world of seed ``s``; ``reset()`` without a seed takes
    ``seed_base, seed_base + 1, ...`` so a run never repeats a world by accident; after
    ``reset(seed=s)`` the unseeded resets go on with ``s + 1, s + 2, ...`` (so a seeded
    run is reproducible as Gymnasium asks).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, world: str = "stones", seed_base: int = 0, noise: bool = False,
                 config: dict[str, Any] | None = None, actions: int | str = 3,
                 hold_height_m: float = 5.0, ceiling: float | None = None,
                 render_mode: str | None = None) -> None:
        """``actions=2`` (or ``"height_hold"``) is the paper's real-flight network (forward
        speed, yaw rate): the controller holds ``hold_height_m`` (start and goal at that
        height) with the firmware's clamped P-controller; ``3`` (``"full"``) adds vertical
        speed. ``ceiling`` fails an episode above it (m)."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' is supported")
        self.render_mode = render_mode
        if isinstance(actions, str):
            if actions not in ACTION_KINDS:
                raise ValueError(f"actions={actions!r}: expected one of {sorted(ACTION_KINDS)} or 2/3")
            actions = ACTION_KINDS[actions]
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
        self._next_seed = int(seed) + 1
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

    def render(self):
        """With ``render_mode="rgb_array"``: uint8 [400, 900, 3], the depth input (near =
        bright) left, the top-down world with the path so far right. None otherwise."""
        if self.render_mode != "rgb_array":
            return None
        h, w, rgb = self._native.render_rgb()
        return np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3).copy()

    def reference_depth(self) -> np.ndarray:
        """The DeepSHAP reference image: flight height, no obstacle, network units [80, 100]."""
        return np.frombuffer(self._native.reference_depth(), dtype="<f4").reshape(80, 100).copy()

    def pose(self):
        """(position NED, yaw, goal NED) of the running episode."""
        return self._native.pose()

    def metrics(self) -> dict[str, Any]:
        """The harness's per-episode metrics (outcome, time, path, min obstacle distance, ...)."""
        return json.loads(self._native.metrics_json())


def _register() -> None:
    for env_id, world in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="xnav_gym:XnavEnv", kwargs={"world": world})


_register()
