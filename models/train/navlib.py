"""Shared pieces of the depth-driven ("a policy that sees") trainers: the environment wrapper
with the 2-action height hold, the privileged lateral-avoidance expert, rollouts and a
Python evaluation loop (also with the depth input zeroed).

The height hold for 2-action models is the firmware's (``xnav_policy`` ``hold_vz``):
``v_z_up = clamp(1.0 * (hold_height_m - h), -1, 1)`` m/s with ``h = -pos_ned.z``; the
3-action Python env gets it as its middle tanh action (the v_z range is -1..1 m/s, so the
tanh value equals the m/s value).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tools"))
import actor as A  # noqa: E402

YAW_MAX = 60.0 * math.pi / 180.0
V_MAX = 4.0
HOLD_KP = 1.0
HOLD_VZ_MAX = 1.0


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def hold_vz(hold_m: float, height_m: float) -> float:
    """The firmware's height hold (m/s, up positive)."""
    return float(np.clip(HOLD_KP * (hold_m - height_m), -HOLD_VZ_MAX, HOLD_VZ_MAX))


class NavEnv:
    """`xnav_gym.XnavEnv` plus the height hold for 2-action policies.

    ``actions`` 2: ``step([v_xy, yaw_rate])`` (tanh units), the hold supplies v_z;
    ``actions`` 3: ``step([v_xy, v_z, yaw_rate])`` unchanged."""

    def __init__(self, world: str, actions: int, flight_height_m: float | None = None,
                 max_height_m: float | None = None, hold_height_m: float | None = None,
                 noise: bool = False, reward: dict | None = None):
        import xnav_gym

        cfg: dict = {}
        if reward:
            cfg["reward"] = dict(reward)
        if flight_height_m is not None:
            cfg["world"] = {"flight_height_m": float(flight_height_m)}
        if max_height_m is not None:
            cfg["max_height_m"] = float(max_height_m)
        self.env = xnav_gym.XnavEnv(world=world, config=cfg, noise=noise)
        self.actions = actions
        self.hold = hold_height_m if hold_height_m is not None else (flight_height_m or 2.0)
        self.world = world
        self.cfg = cfg

    def reset(self, seed: int):
        return self.env.reset(seed=seed)

    def pose(self):
        return self.env.pose()

    def lidar(self, offsets, dz, max_m):
        return self.env._native.lidar(offsets, dz, max_m)

    def full_action(self, a) -> np.ndarray:
        a = np.asarray(a, dtype=np.float32).reshape(-1)
        if self.actions == 3:
            return a
        pos, _, _ = self.env.pose()
        vz = hold_vz(self.hold, -float(pos[2]))
        return np.array([a[0], vz, a[1]], dtype=np.float32)

    def step(self, a):
        return self.env.step(self.full_action(a))

    def reference_depth(self) -> np.ndarray:
        return self.env.reference_depth()


class LateralExpert:
    """Privileged expert that flies at one height and passes obstacles at the side.

    It knows the true pose and goal and ray-casts (``lidar``) a fan of horizontal rays
    (-45..45 deg, the camera's 87 deg FOV) at its height and a few levels around it. An
    obstacle surface within ``w_m`` of the flight line and closer than ``trig_m`` ahead
    triggers the avoidance: slow down (to a stop at ``stop_m``) and turn at full rate. The
    turn direction (``side``):

    * ``memory``: the way it is already turning (the measured yaw rate, a state feature the
      student sees) if that is over 30 % of the limit, else toward the goal side (xi, a
      state feature), else (goal dead ahead) the privileged freer side;
    * ``free``: the privileged freer side (sum of ray ranges), committed until clear;
    * ``right``: always right (no side information needed at all);
    * ``blind``: no avoidance (what a policy that ignores depth would do).

    Otherwise it turns to the goal (rate capped at ``goal_yaw_frac`` of the limit) and
    flies at up to 4 m/s. For 3 actions the height target is ``cruise_h`` above the ground,
    gliding down to the goal height over the last metres; for 2 actions the height is the
    hold's and the expert gives [v_xy, yaw_rate]."""

    OFFSETS_DEG = np.arange(-45, 46, 5)

    def __init__(self, env: NavEnv, side: str = "memory", cruise_h: float = 5.0, goal_h: float = 5.0,
                 levels=(-0.9, 0.0, 0.9), w_m: float = 1.6, trig_m: float = 6.0, stop_m: float = 2.2,
                 goal_yaw_frac: float = 0.6, glide: float = 0.7, glide_end_m: float = 1.5,
                 goal_v_span: float = 2.0, goal_v_min: float = 0.35, fan_trig_m: float = 0.0,
                 v_max: float = V_MAX):
        self.env = env
        self.side = side
        self.cruise_h = cruise_h
        self.goal_h = goal_h
        self.levels = list(levels)
        self.w_m = w_m
        self.trig_m = trig_m
        self.stop_m = stop_m
        self.goal_yaw_frac = goal_yaw_frac
        self.glide = glide
        self.glide_end_m = glide_end_m
        self.goal_v_span = goal_v_span
        self.goal_v_min = goal_v_min
        self.fan_trig_m = fan_trig_m
        self.v_max = v_max
        self.off = np.radians(self.OFFSETS_DEG).astype(np.float32)
        self.off_list = self.off.tolist()
        self.commit = 0
        self.clear = 0

    def reset(self) -> None:
        self.commit = 0
        self.clear = 0

    def scan(self) -> np.ndarray:
        r = np.full(len(self.off), 15.0, dtype=np.float32)
        for dz in self.levels:
            r = np.minimum(r, np.asarray(self.env.lidar(self.off_list, dz, 15.0), dtype=np.float32))
        return r

    def __call__(self, depth: np.ndarray, state: np.ndarray) -> np.ndarray:
        pos, yaw, goal = self.env.pose()
        dn, de = goal[0] - pos[0], goal[1] - pos[1]
        dxy = math.hypot(dn, de)
        h = -float(pos[2])
        xi = wrap_pi(math.atan2(de, dn) - yaw)
        yaw_meas = (float(state[5]) - 0.5) * 2.0 * YAW_MAX

        # heading to the goal, full speed when facing it; never a standstill when the way
        # ahead is clear (a stop while turning back to the goal re-triggers the avoidance)
        v = self.v_max * float(np.clip(1.0 - abs(xi) / self.goal_v_span, self.goal_v_min, 1.0))
        yaw_rate = float(np.clip(1.5 * xi, -self.goal_yaw_frac * YAW_MAX, self.goal_yaw_frac * YAW_MAX))
        if dxy < 4.0:
            v = min(v, 0.4 + 0.4 * dxy)

        if self.side != "blind":
            rng = self.scan()
            lateral = np.abs(np.sin(self.off)) * rng
            fwd = np.cos(self.off) * rng
            hit = (lateral < self.w_m) & (rng < 15.0)
            d_ahead = float(fwd[hit].min()) if hit.any() else 99.0
            # fan trigger: anything in the camera's horizontal FOV closer than fan_trig_m
            # counts as ahead (what a GAP student sees: near stuff, wherever it is)
            if self.fan_trig_m > 0.0:
                fan = float(rng.min())
                if fan < self.fan_trig_m:
                    d_ahead = min(d_ahead, self.stop_m + (fan / self.fan_trig_m) * (self.trig_m - self.stop_m))
            if d_ahead < self.trig_m and dxy > 2.5:
                if self.side == "memory":
                    if abs(yaw_meas) > 0.3 * YAW_MAX:
                        s = 1 if yaw_meas > 0 else -1
                    elif abs(xi) > 0.05:
                        s = 1 if xi > 0 else -1
                    else:
                        s = self.free_side(rng)
                elif self.side == "free":
                    if self.commit == 0:
                        self.commit = self.free_side(rng)
                    s = self.commit
                else:  # right
                    s = 1
                self.clear = 0
                yaw_rate = s * YAW_MAX
                v = min(v, V_MAX * float(np.clip((d_ahead - self.stop_m) / (self.trig_m - self.stop_m), 0.0, 1.0)))
            else:
                self.clear += 1
                if self.clear > 10:
                    self.commit = 0
            # something close at the side (not ahead): do not race past it
            near = float(rng.min())
            if near < 2.5:
                v = min(v, 1.5)

        out_v = v / (V_MAX / 2.0) - 1.0
        out_yaw = yaw_rate / YAW_MAX
        if self.env.actions == 2:
            return np.array([out_v, out_yaw], dtype=np.float32).clip(-1.0, 1.0)
        target = self.goal_h + float(np.clip(self.glide * (dxy - self.glide_end_m), 0.0, self.cruise_h - self.goal_h))
        vz = float(np.clip(1.5 * (target - h), -1.0, 1.0))
        return np.array([out_v, vz, out_yaw], dtype=np.float32).clip(-1.0, 1.0)

    def free_side(self, rng: np.ndarray) -> int:
        left = float(np.minimum(rng[self.off < 0], 10.0).sum())
        right = float(np.minimum(rng[self.off > 0], 10.0).sum())
        return 1 if right >= left else -1


def policy_action(actor, obs, zero_depth: bool = False) -> np.ndarray:
    d = obs["depth"][None]
    if zero_depth:
        d = np.zeros_like(d)
    with torch.no_grad():
        return actor(torch.from_numpy(d), torch.from_numpy(obs["state"][None]))[0].numpy()


def rollout(env: NavEnv, expert, seed: int, actor=None, beta: float = 1.0, rng=None, buf=None,
            zero_depth: bool = False, trace=None):
    """One episode. The expert labels every observation (into `buf`); with probability
    1 - beta the student's action is flown instead of the expert's."""
    obs, _ = env.reset(seed)
    if expert is not None:
        expert.reset()
    done, info, total, steps = False, {}, 0.0, 0
    min_obs = 99.0
    while not done:
        a = None
        if expert is not None and (buf is not None or actor is None or beta > 0.0):
            a_exp = expert(obs["depth"], obs["state"])
            if buf is not None:
                buf.add(obs["depth"], obs["state"], a_exp)
            a = a_exp
        if actor is not None and (beta <= 0.0 or rng.random() >= beta):
            a = policy_action(actor, obs, zero_depth)
        if trace is not None:
            trace.append((obs, a))
        obs, r, term, trunc, info = env.step(a)
        total += r
        steps += 1
        min_obs = min(min_obs, float(info.get("nearest_obstacle_m", 99.0)))
        done = term or trunc
    return {"outcome": info.get("outcome") or "timeout", "reward": round(total, 2), "steps": steps,
            "min_obstacle_m": round(min_obs, 3)}


def summarise(res) -> dict:
    outs = [r["outcome"] for r in res]
    n = max(1, len(res))
    return {
        "episodes": len(res),
        "success": outs.count("success") / n,
        "crash": outs.count("crash") / n,
        "timeout": outs.count("timeout") / n,
        "out_of_area": outs.count("out_of_area") / n,
        "reward": round(float(np.mean([r["reward"] for r in res])), 3) if res else 0.0,
        "steps": sum(r["steps"] for r in res),
        "min_obstacle_m": round(min([r["min_obstacle_m"] for r in res] or [99.0]), 3),
    }


def evaluate(env: NavEnv, actor, seeds, zero_depth: bool = False, expert=None) -> dict:
    if actor is not None:
        res = [rollout(env, None, s, actor=actor, beta=0.0, zero_depth=zero_depth) for s in seeds]
    else:
        res = [rollout(env, expert, s) for s in seeds]
    return summarise(res)


class Buffer:
    """Aggregated DAgger data: depth as float16, state, expert action; reservoir once full."""

    def __init__(self, cap: int, actions: int, seed: int = 12345):
        self.depth = np.zeros((cap, 1, 80, 100), dtype=np.float16)
        self.state = np.zeros((cap, 6), dtype=np.float32)
        self.action = np.zeros((cap, actions), dtype=np.float32)
        self.n = 0
        self.seen = 0
        self.cap = cap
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
        self.depth[i] = depth
        self.state[i] = state
        self.action[i] = action


def world_args(task: str) -> dict:
    """The two tasks: trees (2 actions, 5 m hold) and stones with a 4 m ceiling (3 actions)."""
    if task == "trees":
        return dict(world="trees", actions=2, flight_height_m=5.0, max_height_m=None, hold_height_m=5.0)
    if task == "stones4":
        return dict(world="stones", actions=3, flight_height_m=None, max_height_m=4.0, hold_height_m=None)
    if task == "stones":
        return dict(world="stones", actions=3, flight_height_m=None, max_height_m=None, hold_height_m=None)
    raise ValueError(task)


def make_expert(env: NavEnv, task: str, side: str, cruise_h: float | None = None, **kw) -> LateralExpert:
    if task == "trees":
        return LateralExpert(env, side=side, cruise_h=5.0, goal_h=5.0, levels=(-1.05, 0.0, 1.05), **kw)
    return LateralExpert(env, side=side, cruise_h=cruise_h or 3.3, goal_h=2.0, levels=(0.0, 0.5, 0.95), **kw)
