"""Closed-loop rollouts: each plan's executed segment, its costs on the executed states and the return to go."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from magnified.config import ConfigError, load_config
from magnified.inputs.codec import encode_plan, upsample
from magnified.inputs.tokenizer import build_tokenizer
from magnified.io.rollout import RolloutData, RolloutLimits
from magnified.policy.planner import ModelPlanner
from magnified.rl.rewards import Reward
from sim.rollouts import collect, collect_closed_loop_rollouts, collect_highway_rollouts, returns_to_go
from tests.fixtures import scene_with_overlap_at, straight_road_scene
from tests.magnified.policy.test_planner import ScriptedPolicy

STRAIGHT = np.stack([np.arange(1, 17) * 5.0, np.zeros(16)], axis=1)  # 10 m/s along the lane, ego frame


@pytest.fixture
def planner():
    cfg = load_config(None, ["actor.mode=closed_loop", "actor.replan_every=10", "rl.gamma_replan=0.5",
                             "reward.imitation=0.0"])
    tok = build_tokenizer(cfg.tokenizer)
    return ModelPlanner(ScriptedPolicy(tok, encode_plan(STRAIGHT)), tok, cfg)


def drive_scenes(planner, scenes, samples=2):
    return collect_closed_loop_rollouts(planner, Reward(planner.cfg.reward), scenes, samples_per_scene=samples,
                                        run="r", actor_id="a0", policy_version=3, seed=1, batch_index=7)


def test_every_plan_is_a_rollout_of_its_executed_segment(planner):
    rollouts = drive_scenes(planner, [straight_road_scene()])
    assert len(rollouts) == 2 * 8  # 2 drives x 80 steps / 10 per re-plan
    for sample in range(2):
        drive = [r for r in rollouts if r.episode_id == f"a0:7:0:{sample}"]
        assert [r.replan_index for r in drive] == list(range(8))
        assert [r.time_index for r in drive] == [10 + 10 * i for i in range(8)]
        for r in drive:
            assert r.mode == "closed_loop" and r.executed_xy.shape == (10, 2)
            # Waypoint dynamics drive the plan exactly: the executed path is the plan's first second, and
            # it starts where the ego stood at the re-plan (the rollout's frame).
            np.testing.assert_allclose(r.executed_xy, upsample(r.waypoints, 2.0, 10.0)[:10], atol=1e-3)
            assert not r.overlap_counts.any() and not r.offroad.any() and np.all(r.token_rewards == 0)
    first = [r for r in rollouts if r.replan_index == 0]
    assert first[0].group_id == first[1].group_id == "a0:7:0"  # the t0 plans start from one state
    assert len({r.group_id for r in rollouts if r.replan_index > 0}) == 2 * 7  # later re-plans: groups of one
    back = RolloutData.from_proto(rollouts[5].to_proto(), RolloutLimits())
    assert back.equals(rollouts[5])


def test_costs_land_on_the_executed_segment_and_come_back_as_return_to_go(planner):
    rollouts = drive_scenes(planner, [scene_with_overlap_at(t=25)], samples=1)  # parked car hit from step 25
    executed = [r.reward_terms["executed"] for r in rollouts]
    assert executed[0] == executed[1] == 0 and executed[2] < 0, executed
    hit = rollouts[2]
    assert hit.overlap_counts[:2].any() and not hit.overlap_counts[2:].any()  # only executed waypoints count
    g = returns_to_go(executed, planner.cfg.rl.gamma_replan)
    assert g[-1] == 0 and g[0] == pytest.approx(0.5 * g[1]) and g[1] == pytest.approx(0.5 * (executed[2] + g[2]))
    assert g[1] < 0  # the cost of hitting the car reaches the plans that drove towards it
    for r, gr in zip(rollouts, g):
        assert r.reward_terms["return_to_go"] == pytest.approx(gr, abs=1e-6)
        assert r.token_rewards.sum() == pytest.approx(r.reward_terms["executed"] + gr, abs=1e-5)
    for r in rollouts[:2]:  # no cost of their own: the return to go sits alone on the last executed waypoint
        assert r.token_rewards[r.waypoint_token_ends[1]] == pytest.approx(r.reward_terms["return_to_go"])
        assert np.count_nonzero(r.token_rewards) == 1


@pytest.mark.parametrize("imitation", [[], ["reward.imitation=0.5", "reward.imitation_m=4"]])
def test_closed_loop_alternatives_price_the_executed_waypoints_against_the_simulated_agents(imitation):
    """Log agents and waypoint dynamics drive the log here, so each re-plan's alternatives must be the open-loop
    ones on the log scene at that time, cut to the executed waypoints (the imitation term's too)."""
    from magnified.rl.alternatives import IntegerTokens, alternatives
    from magnified.types.route import with_route
    from tests.fixtures import AgentSpec

    cfg = load_config(None, ["actor.mode=closed_loop", "actor.replan_every=10", "rl.counterfactual=1", *imitation])
    tok = build_tokenizer(cfg.tokenizer)
    planner = ModelPlanner(ScriptedPolicy(tok, encode_plan(STRAIGHT)), tok, cfg)
    scene = straight_road_scene(agents=(AgentSpec(x=40.0, y=3.7, length=4.5, width=2.0),))  # parked, next lane
    rollouts = drive_scenes(planner, [scene], samples=1)
    table, reward = IntegerTokens(tok), Reward(cfg.reward)
    priced = 0
    for r in rollouts:
        assert len(r.alt_positions) and r.alt_positions.max() <= r.waypoint_token_ends[1]  # executed waypoints only
        plan = planner.plan([with_route(scene.with_current_time(r.time_index)).in_ego_frame()], greedy=True)[0]
        log = with_route(scene.with_current_time(r.time_index)).in_ego_frame()
        want = alternatives(log, plan, reward, table, cfg.rl.counterfactual_radius)
        keep = want.positions <= r.waypoint_token_ends[1]
        np.testing.assert_array_equal(r.alt_positions, want.positions[keep])
        np.testing.assert_array_equal(r.alt_token_ids, want.token_ids[keep])
        np.testing.assert_allclose(r.alt_reward_deltas, want.reward_deltas[keep], atol=1e-6)
        priced += int((r.alt_reward_deltas < 0).sum())
    assert priced > 0  # moving into the parked car or off the road costs something on some re-plan


class BranchPolicy:
    """Sampling K > 1 plans per input: plan j drives straight on (j even) or stands still (j odd); any other
    call (the median continuation) drives straight on."""

    device = torch.device("cpu")

    def __init__(self, tokenizer):
        self.tok = tokenizer
        self.texts = [encode_plan(STRAIGHT), encode_plan(np.zeros((16, 2)))]

    def sample(self, images, prompt_ids, prompt_mask, *, max_new_tokens, temperature, greedy, generator=None,
               median=False, samples=1):
        rows = [self.texts[j % 2 if samples > 1 else 0] for _ in range(images.shape[0]) for j in range(samples)]
        ids = [list(self.tok.encode(t).ids) + [self.tok.eos_id] for t in rows]
        n = max(map(len, ids))
        tokens = torch.tensor([i + [self.tok.pad_id] * (n - len(i)) for i in ids])
        mask = torch.tensor([[k < len(i) for k in range(n)] for i in ids])
        return SimpleNamespace(tokens=tokens, logprobs=torch.full((len(ids), n), -0.5) * mask, mask=mask)


def test_branches_fork_a_group_at_every_replan_point_and_are_continued_by_the_median_plan(planner):
    cfg = dataclasses.replace(planner.cfg, actor=dataclasses.replace(planner.cfg.actor, branching=True,
                                                                     samples_per_scene=2))
    branched = ModelPlanner(BranchPolicy(planner.tokenizer), planner.tokenizer, cfg)
    rollouts = collect(branched, Reward(cfg.reward), [scene_with_overlap_at(t=25)], cfg, run="r", actor_id="a0",
                       policy_version=3, seed=1, batch_index=7)
    assert len(rollouts) == 2 * 8, "K plans at each of the drive's 8 re-plan points"
    assert {r.episode_id for r in rollouts} == {"a0:7:0"} and all(r.mode == "closed_loop" for r in rollouts)
    groups = {}
    for r in rollouts:
        groups.setdefault(r.group_id, []).append(r)
    assert len(groups) == 8 and all(len(g) == 2 for g in groups.values())
    assert [g[0].replan_index for g in groups.values()] == list(range(8)) and "a0:7:0" in groups
    assert [g[0].time_index for g in groups.values()] == [10 + 10 * i for i in range(8)], "the drive goes on along branch 0"
    on, still = groups["a0:7:0"]
    np.testing.assert_allclose(on.executed_xy, upsample(STRAIGHT, 2.0, 10.0)[:10], atol=1e-3)
    np.testing.assert_allclose(still.executed_xy, 0.0, atol=1e-3)
    for r in (on, still):
        assert r.reward_terms["executed"] == 0  # the car is hit from step 25 on: after the first segment
        assert r.token_rewards.sum() == pytest.approx(r.reward_terms["return_to_go"], abs=1e-5)
    # Both continuations drive into the parked car; the branch that stood still for a second hits it a
    # re-plan later, so its cost comes back discounted once more (gamma_replan = 0.5).
    assert on.reward_terms["return_to_go"] < still.reward_terms["return_to_go"] < 0
    assert still.reward_terms["return_to_go"] == pytest.approx(0.5 * on.reward_terms["return_to_go"], rel=0.2)


def test_branching_needs_a_world_that_can_be_forked(planner):
    cfg = load_config("configs/highway.toml", ["actor.mode=closed_loop", "actor.branching=true"])
    with pytest.raises(ConfigError, match="can't be forked"):
        collect(planner, Reward(cfg.reward), [], cfg, run="r", actor_id="a", policy_version=0, seed=0)


def test_replan_every_must_fall_between_waypoints(planner):
    cfg = dataclasses.replace(planner.cfg, actor=dataclasses.replace(planner.cfg.actor, replan_every=7))
    with pytest.raises(ConfigError, match="multiple"):
        collect_closed_loop_rollouts(planner, Reward(cfg.reward), [straight_road_scene()], samples_per_scene=1,
                                     run="r", actor_id="a", policy_version=0, seed=0, cfg=cfg)


def test_closed_loop_leaves_the_open_loop_median_plans_out(planner):
    cfg = load_config(None, ["actor.mode=closed_loop", "actor.replan_every=10", "rl.counterfactual=3",
                             "actor.median_plans=true", "actor.samples_per_scene=2"])
    rollouts = collect(ModelPlanner(planner.policy, planner.tokenizer, cfg), Reward(cfg.reward),
                       [straight_road_scene()], cfg, run="r", actor_id="a0", policy_version=0, seed=1)
    assert len(rollouts) == 2 * 8 and {r.mode for r in rollouts} == {"closed_loop"}
    assert all(r.decoding == "" for r in rollouts), "every closed-loop rollout is a sampled plan"


def test_highway_closed_loop_drives_live_episodes_against_their_traffic():
    cfg = load_config("configs/highway.toml", ["actor.mode=closed_loop", "rl.counterfactual=1"])
    tok = build_tokenizer(cfg.tokenizer)
    planner = ModelPlanner(ScriptedPolicy(tok, encode_plan(STRAIGHT * 2.5)), tok, cfg)  # 25 m/s along the lane
    rollouts = collect_highway_rollouts(planner, Reward(cfg.reward), 1, samples_per_scene=2, run="r", actor_id="a",
                                        policy_version=0, seed=0)
    assert len(rollouts) == 2 * 8 and all(r.mode == "closed_loop" for r in rollouts)
    assert rollouts[0].group_id == rollouts[8].group_id  # the two live copies start from one state
    for r in rollouts:
        assert r.executed_xy.shape == (10, 2) and np.isfinite(r.executed_xy).all()
        assert np.all(np.diff(r.executed_xy[:, 0]) > 0), "the ego drives forward along its plan"
        assert np.isfinite(r.token_rewards).all() and "return_to_go" in r.reward_terms
        # the executed waypoints' alternatives, priced against highway-env's traffic as it drove
        assert len(r.alt_positions) and r.alt_positions.max() <= r.waypoint_token_ends[1]
    assert any((r.alt_reward_deltas < 0).any() for r in rollouts)  # a lane's width off: the next car or the edge


@pytest.mark.parametrize("branching", [False, True])
def test_the_progress_term_pays_each_segment_the_route_it_drove(planner, branching):
    cfg = dataclasses.replace(planner.cfg, reward=dataclasses.replace(planner.cfg.reward, progress=0.1),
                              actor=dataclasses.replace(planner.cfg.actor, branching=branching, samples_per_scene=2))
    scene = straight_road_scene(yaw=-0.4, origin=(5.0, 8.0))  # world frame: the route is kept there
    rollouts = collect(ModelPlanner(planner.policy, planner.tokenizer, cfg), Reward(cfg.reward), [scene], cfg,
                       run="r", actor_id="a0", policy_version=0, seed=1)
    assert len(rollouts) == 2 * 8
    for r in rollouts:  # 10 m/s for the 1 s of each segment; the median continuations drive on the same way
        assert r.reward_terms["progress"] == pytest.approx(1.0, rel=1e-3)
        assert r.reward_terms["executed"] == pytest.approx(1.0, rel=1e-3)
        later = 7 - r.replan_index
        assert r.reward_terms["return_to_go"] == pytest.approx(sum(0.5 ** j for j in range(1, later + 1)), rel=1e-3)


def test_the_near_edge_term_prices_each_executed_segments_clearance(planner):
    cfg = dataclasses.replace(planner.cfg, reward=dataclasses.replace(planner.cfg.reward, near_edge=0.2, near_m=1.0))
    scene = straight_road_scene(yaw=0.3, origin=(-4.0, 2.0))
    rollouts = collect(ModelPlanner(planner.policy, planner.tokenizer, cfg), Reward(cfg.reward), [scene], cfg,
                       run="r", actor_id="a0", policy_version=0, seed=1)
    for r in rollouts:  # lane 0's centre, a 2 m wide ego: 0.85 m from the edge, 0.15 of a near miss per waypoint
        assert not r.offroad.any()
        assert r.reward_terms["near_edge"] == pytest.approx(-0.2 * 0.15 * 2, rel=1e-3)
        assert r.reward_terms["executed"] == pytest.approx(-0.2 * 0.15 * 2, rel=1e-3)


def test_the_imitation_term_prices_the_executed_paths_distance_from_the_log(planner):
    cfg = dataclasses.replace(planner.cfg, reward=dataclasses.replace(planner.cfg.reward, imitation=0.1,
                                                                      imitation_m=10.0))
    slow = np.stack([np.arange(1, 17) * 3.0, np.zeros(16)], axis=1)  # 6 m/s; the log drives on at 10 m/s
    slow_planner = ModelPlanner(ScriptedPolicy(planner.tokenizer, encode_plan(slow)), planner.tokenizer, cfg)
    fast = collect(ModelPlanner(planner.policy, planner.tokenizer, cfg), Reward(cfg.reward),
                   [straight_road_scene(yaw=0.3, origin=(-4.0, 2.0))], cfg, run="r", actor_id="a0", policy_version=0,
                   seed=1)
    lagging = collect(slow_planner, Reward(cfg.reward), [straight_road_scene(yaw=0.3, origin=(-4.0, 2.0))], cfg,
                      run="r", actor_id="a0", policy_version=0, seed=1)
    assert all(r.reward_terms["imitation"] == pytest.approx(0.0, abs=1e-3) for r in fast)  # on the log's path
    # re-plan r starts 4 m * r behind the log and falls 0.4 m further behind each step: waypoints at 2 and 4 m more
    for r in lagging:
        gap = 4.0 * r.replan_index + np.array([2.0, 4.0])
        assert r.reward_terms["imitation"] == pytest.approx(-0.1 * np.minimum(gap / 10.0, 1.0).sum(), abs=2e-3)
