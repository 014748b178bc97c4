"""The Gymnasium env magnified/LogReplay-v0: passes check_env, is seeded, rewards -overlap and -off-road."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim.env  # noqa: F401  (registers the env)
from magnified.config import load_config
from tests.fixtures import lead_braking_scene, scene_offroad_at, scene_with_overlap_at, straight_road_scene

CFG = load_config(None, ["reward.imitation=0.0"])  # the safety terms alone (the imitation term's test is below)


def _straight_plan(speed: float) -> np.ndarray:
    n, hz = CFG.trajectory.num_waypoints, CFG.trajectory.output_hz
    t = (np.arange(n) + 1) / hz
    return np.stack([speed * t, np.zeros(n)], -1).astype(np.float32)  # (N, 2) ego frame


def test_check_env_passes():
    env = gym.make("magnified/LogReplay-v0", scenes=[lead_braking_scene(), straight_road_scene()], render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings count as failures
        check_env(env.unwrapped)
    frame = env.unwrapped.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3


def test_reset_is_seeded_and_the_episode_truncates_after_8_s():
    env = gym.make("magnified/LogReplay-v0", scenes=[straight_road_scene(), lead_braking_scene()], config=CFG)
    a, info_a = env.reset(seed=3)
    b, info_b = env.reset(seed=3)
    assert info_a == info_b and all(np.array_equal(a[k], b[k]) for k in a)
    assert env.observation_space.contains(a)
    steps, done = 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(_straight_plan(10.0))
        assert env.observation_space.contains(obs)
        steps, done = steps + 1, terminated or truncated
    assert truncated and not terminated and steps == 80 // CFG.eval.replan_every


@pytest.mark.parametrize("make_scene, term", [(lambda: scene_with_overlap_at(t=3), "overlap"),
                                              (lambda: scene_offroad_at(t=3), "offroad")])
def test_reward_is_minus_overlap_and_minus_offroad(make_scene, term):
    env = gym.make("magnified/LogReplay-v0", scenes=[make_scene()], config=CFG)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(_straight_plan(10.0))  # drive straight into it
    assert info[term] > 0
    w_o = CFG.reward.w_o
    assert reward == pytest.approx(-(1 - w_o) * info["overlap"] - w_o * info["offroad"])
    assert reward < 0
    # Standing still in the same scene costs nothing.
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros_like(_straight_plan(0.0)))
    assert reward == 0.0 and info["overlap"] == 0 and info["offroad"] == 0


def test_observation_is_in_the_ego_frame():
    env = gym.make("magnified/LogReplay-v0", scenes=[scene_with_overlap_at(t=20, yaw=1.0, origin=(50.0, 20.0))], config=CFG)
    obs, _ = env.reset(seed=0)
    assert obs["agents_valid"][0] == 1 and obs["agents_valid"][1:].sum() == 0
    x, y = obs["agents"][0, :2]
    assert x > 5.0 and abs(y) < 1e-3  # the parked car is straight ahead whatever the world yaw
    np.testing.assert_allclose(obs["ego"][0], 10.0, atol=1e-4)


def test_reward_is_the_rl_reward_with_its_scale_and_terms():
    """The env scores with magnified.rl.rewards.Reward: reward.scale = 0 leaves no reward, and an optional
    term (comfort) shows up in the reward and in info, as it does for RLFT."""
    scene = scene_with_overlap_at(t=3)
    zero = load_config(None, ["reward.scale=0.0"])
    env = gym.make("magnified/LogReplay-v0", scenes=[scene], config=zero)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(_straight_plan(10.0))
    assert info["overlap"] > 0 and reward == 0.0
    comfort = load_config(None, ["reward.comfort=0.1", "reward.imitation=0.0"])
    env = gym.make("magnified/LogReplay-v0", scenes=[straight_road_scene()], config=comfort)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(_straight_plan(25.0))  # a jump from 10 m/s to 25 m/s: jerk
    assert info["reward_comfort"] < 0 and reward == pytest.approx(sum(v for k, v in info.items() if k.startswith("reward_")))


@pytest.mark.parametrize("speed", [10.0, 6.0])
def test_the_imitation_term_measures_the_executed_steps_against_the_log(speed):
    """The log drives on at 10 m/s: holding 6 m/s falls 0.4 m further behind it every 10 Hz step."""
    cfg = load_config(None, ["reward.imitation=0.1", "reward.imitation_m=10", "reward.safety=0"])
    env = gym.make("magnified/LogReplay-v0", scenes=[straight_road_scene(ego_speed=10.0)], config=cfg)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(_straight_plan(speed))
    steps = env.unwrapped.replan_every
    behind = (10.0 - speed) * 0.1 * np.arange(1, steps + 1)  # [m] at each executed step
    assert info["reward_imitation"] == pytest.approx(-0.1 * np.minimum(behind / 10.0, 1.0).sum(), abs=1e-3)
    assert reward == pytest.approx(info["reward_imitation"])
