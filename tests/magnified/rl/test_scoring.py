"""Scoring a sampled plan: the reward's terms on its waypoints, route progress included."""
from __future__ import annotations

import numpy as np
import pytest

from magnified.config import load_config
from magnified.inputs.codec import encode_plan
from magnified.inputs.tokenizer import build_tokenizer
from magnified.policy.planner import ModelPlanner
from magnified.rl.rewards import Reward
from magnified.rl.scoring import collect_rollouts
from tests.fixtures import straight_road_scene
from tests.magnified.policy.test_planner import ScriptedPolicy


@pytest.mark.parametrize("speed", [10.0, 4.0])
def test_the_progress_term_pays_the_route_arc_length_each_waypoint_gains(speed):
    cfg = load_config(None, ["reward.progress=0.1"])
    tok = build_tokenizer(cfg.tokenizer)
    plan = np.stack([np.arange(1, 17) * speed / 2, np.zeros(16)], axis=1)  # along the logged lane at `speed`
    planner = ModelPlanner(ScriptedPolicy(tok, encode_plan(plan)), tok, cfg)
    # A world-frame scene, rotated and shifted: the route is moved into the plan's frame with it.
    scene = straight_road_scene(ego_speed=10.0, yaw=0.7, origin=(30.0, -12.0))
    (r,) = collect_rollouts(planner, Reward(cfg.reward), [scene], samples_per_scene=1, run="r", actor_id="a",
                            policy_version=0, seed=0)
    assert r.reward_terms["progress"] == pytest.approx(0.1 * 8 * speed, rel=1e-3)  # 8 s along the route
    ends = r.waypoint_token_ends
    np.testing.assert_allclose(r.token_rewards[ends], 0.1 * speed / 2, rtol=1e-3)  # each waypoint its 0.5 s
    assert np.count_nonzero(r.token_rewards) == 16


@pytest.mark.parametrize("speed", [10.0, 6.0])
def test_the_imitation_term_prices_a_sampled_plans_distance_from_the_log(speed):
    cfg = load_config(None, ["reward.imitation=0.1", "reward.imitation_m=10"])
    tok = build_tokenizer(cfg.tokenizer)
    plan = np.stack([np.arange(1, 17) * speed / 2, np.zeros(16)], axis=1)  # the log drives on at 10 m/s
    planner = ModelPlanner(ScriptedPolicy(tok, encode_plan(plan)), tok, cfg)
    scene = straight_road_scene(ego_speed=10.0, yaw=0.7, origin=(30.0, -12.0))  # world frame: moved with the plan
    (r,) = collect_rollouts(planner, Reward(cfg.reward), [scene], samples_per_scene=1, run="r", actor_id="a",
                            policy_version=0, seed=0)
    behind = np.minimum((10.0 - speed) * np.arange(1, 17) / 2 / 10.0, 1.0)  # waypoint k lags the log by (10 - v) k/2 m
    assert r.reward_terms["imitation"] == pytest.approx(-0.1 * behind.sum(), abs=1e-4)
    assert r.reward_terms["overlap"] == 0.0 and r.reward_terms["offroad"] == 0.0
