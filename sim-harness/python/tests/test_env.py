"""Smoke test of the Gymnasium env over sim-harness (CI runs it after `maturin develop`)."""
import importlib
import os

import numpy as np
import gymnasium as gym
from gymnasium.utils.env_checker import check_env

import xnav_gym


def test_passes_gymnasium_checker():
    env = xnav_gym.XnavEnv()
    check_env(env, skip_render_check=True)


def test_same_seed_same_episode_bit_for_bit():
    runs = []
    for _ in range(2):
        env = xnav_gym.XnavEnv()
        obs, _ = env.reset(seed=42)
        trace = [obs["depth"].tobytes(), obs["state"].tobytes()]
        for k in range(30):
            obs, r, term, trunc, info = env.step(np.array([0.3, 0.0, 0.2 * np.sin(k)], dtype=np.float32))
            trace += [obs["depth"].tobytes(), obs["state"].tobytes(), np.float32(r).tobytes()]
            if term or trunc:
                break
        runs.append(trace)
    assert runs[0] == runs[1]


def test_observation_is_network_input():
    env = xnav_gym.XnavEnv()
    obs, _ = env.reset(seed=3)
    assert obs["depth"].shape == (1, 80, 100) and obs["depth"].dtype == np.float32
    assert obs["state"].shape == (6,)
    assert 0.0 <= obs["depth"].min() and obs["depth"].max() <= 1.0
    assert np.all((0.0 <= obs["state"]) & (obs["state"] <= 1.0))
    ref = env.reference_depth()
    # a level camera at flight height with no obstacle: sky (0) on top, ground nearer below
    assert ref[0].max() == 0.0 and ref[-1].min() > ref[55].max() >= 0.0


def test_bad_action_does_not_crash():
    env = xnav_gym.XnavEnv()
    env.reset(seed=5)
    obs, r, term, trunc, info = env.step(np.array([np.nan, 0.0, 0.0], dtype=np.float32))
    assert np.isfinite(r)


def test_bad_config_is_a_clear_error():
    try:
        xnav_gym.XnavEnv(config={"no_such_field": 1})
    except ValueError as e:
        assert "no_such_field" in str(e)
    else:
        raise AssertionError("unknown config field accepted")


def test_two_action_env_holds_its_height_and_respects_the_ceiling():
    env = xnav_gym.XnavEnv(world="empty", actions=2, hold_height_m=5.0, ceiling=8.0)
    assert env.action_space.shape == (2,)
    check_env(env, skip_render_check=True)
    env.reset(seed=7)
    pos, _, goal = env.pose()
    assert abs(pos[2] + 5.0) < 1e-4 and abs(goal[2] + 5.0) < 1e-4, "start and goal at 5 m"
    for _ in range(20):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
    # Hovering at the held height: the hold commands (almost) no vertical speed.
    assert abs(info["command"][1]) < 0.1
    assert env.config["max_height_m"] == 8.0
    try:
        env.step(np.zeros(3, dtype=np.float32))
    except ValueError:
        pass
    else:
        raise AssertionError("a 3-value action was accepted by a 2-action env")


def test_registered_ids_take_the_kwargs():
    env = gym.make("xnav/Trees-v0", ceiling=6.0, actions="height_hold", hold_height_m=4.0)
    base = env.unwrapped
    assert base.config["world"]["kind"] == "trees"
    assert base.config["max_height_m"] == 6.0
    assert env.action_space.shape == (2,)
    obs, info = env.reset(seed=3)
    assert abs(base.pose()[0][2] + 4.0) < 1e-4, "held at 4 m"
    stones = gym.make("xnav/Stones-v0")
    assert stones.unwrapped.config["world"]["kind"] == "stones"
    assert stones.action_space.shape == (3,)
    try:
        gym.make("xnav/Stones-v0", actions="hover")
    except ValueError as e:
        assert "height_hold" in str(e)
    else:
        raise AssertionError("unknown model kind accepted")


def test_rgb_array_shows_depth_and_top_down_view():
    env = gym.make("xnav/Stones-v0", render_mode="rgb_array")
    obs, _ = env.reset(seed=4)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (400, 900, 3)
    # Left: the depth input scaled 5x, grey (r == g == b), equal to the observation.
    left = frame[:, :500]
    assert np.array_equal(left[..., 0], left[..., 2])
    want = np.round(np.clip(obs["depth"][0], 0, 1) * 255).astype(np.uint8)
    assert np.array_equal(left[::5, ::5, 0], want)
    # Right: the top-down view, in colour.
    right = frame[:, 500:].astype(int)
    assert (np.abs(right[..., 0] - right[..., 2]) > 20).mean() > 0.1
    for _ in range(5):
        env.step(env.action_space.sample())
    assert not np.array_equal(env.render()[:, :500], left), "the depth view follows the flight"
    check_env(gym.make("xnav/Stones-v0", render_mode="rgb_array").unwrapped)


def _seeded_rollout(envs, steps):
    obs, _ = envs.reset(seed=[21, 22])
    out = [obs["state"].copy()]
    for k in range(steps):
        a = np.tile(np.array([0.4, 0.0, 0.1 * k % 1.0], dtype=np.float32), (2, 1))
        obs, r, term, trunc, info = envs.step(a)
        out += [obs["state"].copy(), r.copy()]
    envs.close()
    return out


def test_async_vector_env_runs_in_subprocesses_like_the_sync_one():
    # "xnav_gym:" makes gymnasium import the package in a fresh (spawned) process.
    make = [lambda: gym.make("xnav_gym:xnav/Stones-v0")] * 2
    a = _seeded_rollout(gym.vector.AsyncVectorEnv(make, context="spawn"), 10)
    f = _seeded_rollout(gym.vector.AsyncVectorEnv(make, context="fork"), 10)
    s = _seeded_rollout(gym.vector.SyncVectorEnv(make), 10)
    assert len(a) == 21
    assert all(np.array_equal(x, y) for x, y in zip(a, s))
    assert all(np.array_equal(x, y) for x, y in zip(f, s))


def test_env_crosses_threads():
    import threading
    env = xnav_gym.XnavEnv()
    env.reset(seed=1)
    got = []
    t = threading.Thread(target=lambda: got.append(env.step(np.zeros(3, dtype=np.float32))[1]))
    t.start()
    t.join()
    assert len(got) == 1 and np.isfinite(got[0])


def _pinned(module):
    """Import a package scripts/test.sh pins: skipped where it is absent, except in that
    env (XNAV_TEST_ENV=1), where a missing one is a failure, not a silent skip."""
    if os.environ.get("XNAV_TEST_ENV") == "1":
        return importlib.import_module(module)
    return __import__("pytest").importorskip(module)


def test_sb3_subproc_vec_env():
    sb3 = _pinned("stable_baselines3")
    from stable_baselines3.common.vec_env import SubprocVecEnv
    venv = SubprocVecEnv([lambda: gym.make("xnav_gym:xnav/Stones-v0")] * 2,
                         start_method="spawn")
    try:
        venv.seed(5)
        obs = venv.reset()
        assert obs["depth"].shape == (2, 1, 80, 100) and obs["state"].shape == (2, 6)
        for _ in range(5):
            obs, r, done, info = venv.step(np.zeros((2, 3), dtype=np.float32))
        assert r.shape == (2,) and np.all(np.isfinite(r))
    finally:
        venv.close()
    assert sb3.__version__
