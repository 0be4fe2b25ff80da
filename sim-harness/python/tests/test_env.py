"""Smoke test of the Gymnasium env over sim-harness (CI runs it after `maturin develop`)."""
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
