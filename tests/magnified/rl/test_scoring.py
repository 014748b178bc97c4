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
    cfg = load_config(None, ["reward.progress=0.1", "reward.imitation=0.0"])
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


class TwoMindedPolicy(ScriptedPolicy):
    """Writes one text when sampling and another when decoding the median plan."""

    def __init__(self, tokenizer, sampled: str, median: str):
        super().__init__(tokenizer, sampled)
        self.sampled_ids, self.median_ids = self.ids, ScriptedPolicy(tokenizer, median).ids

    def sample(self, *args, greedy, **kw):
        self.ids = self.median_ids if greedy else self.sampled_ids
        return super().sample(*args, greedy=greedy, **kw)


def test_median_plans_follow_the_samples_with_their_alternatives_and_train_outside_the_group():
    from magnified.config import ConfigError
    from magnified.rl.batch import rollouts_to_batch

    cfg = load_config(None, ["rl.counterfactual=3"])
    tok = build_tokenizer(cfg.tokenizer)
    fast, slow = (np.stack([np.arange(1, 17) * v / 2, np.zeros(16)], axis=1) for v in (10.0, 6.0))
    planner = ModelPlanner(TwoMindedPolicy(tok, encode_plan(fast), encode_plan(slow)), tok, cfg)
    scenes = [straight_road_scene(ego_speed=10.0), straight_road_scene(ego_speed=10.0, yaw=0.7)]
    kw = dict(samples_per_scene=2, run="r", actor_id="a", policy_version=3, seed=0, batch_index=5)
    out = collect_rollouts(planner, Reward(cfg.reward), scenes, median_plans=True, **kw)
    assert [r.decoding for r in out] == ["", "", "median"] * 2  # each scene's median plan after its samples
    assert [r.group_id for r in out] == ["a:5:0"] * 3 + ["a:5:1"] * 3
    np.testing.assert_allclose(out[5].waypoints, slow, atol=0.01)
    np.testing.assert_allclose(out[0].waypoints, fast, atol=0.01)
    assert all(len(r.alt_positions) > 0 for r in out)
    batch = rollouts_to_batch(out, tok.pad_id)
    assert batch.sampled.tolist() == [True, True, False] * 2
    g = batch.group.tolist()
    assert g[0] == g[1] != g[3] == g[4] and len(set(g)) == 4  # each median plan is a group of its own
    assert len(collect_rollouts(planner, Reward(cfg.reward), scenes, **kw)) == 4  # off by default
    plain = load_config(None, ["rl.counterfactual=0"])
    with pytest.raises(ConfigError, match="rl.counterfactual"):
        collect_rollouts(ModelPlanner(planner.policy, tok, plain), Reward(plain.reward), scenes, median_plans=True,
                         **kw)


def test_median_plans_can_leave_the_imitation_term_out_of_their_alternatives():
    """actor.median_imitation = false: a slow median plan's alternatives are priced as without reward.imitation
    (the road's edges only), while the samples' keep the term and every plan's own reward keeps it."""
    slow = np.stack([np.arange(1, 17) * 6.0 / 2, np.zeros(16)], axis=1)  # the log drives on at 10 m/s
    kw = dict(samples_per_scene=1, run="r", actor_id="a", policy_version=0, seed=0, median_plans=True)
    priced = {}
    for name, flags in (("on", ["reward.imitation=0.2"]), ("off", ["reward.imitation=0.2", "actor.median_imitation=false"]),
                        ("no term", ["reward.imitation=0.0"])):
        cfg = load_config(None, ["rl.counterfactual=3", *flags])
        tok = build_tokenizer(cfg.tokenizer)
        planner = ModelPlanner(TwoMindedPolicy(tok, encode_plan(slow), encode_plan(slow)), tok, cfg)
        priced[name] = collect_rollouts(planner, Reward(cfg.reward), [straight_road_scene(ego_speed=10.0)], **kw)
    (sample, median), (sample_off, median_off), (_, median_none) = priced["on"], priced["off"], priced["no term"]
    assert not np.array_equal(median.alt_reward_deltas, median_none.alt_reward_deltas), "the term prices the log"
    np.testing.assert_array_equal(median_off.alt_reward_deltas, median_none.alt_reward_deltas)
    np.testing.assert_array_equal(sample_off.alt_reward_deltas, sample.alt_reward_deltas)
    assert median_off.reward_terms["imitation"] == median.reward_terms["imitation"] < 0
