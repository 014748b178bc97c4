"""Tests for magnified.rl.rewards: named terms, 10 Hz to waypoint windows, and token placement."""
import numpy as np
import pytest

from magnified.config import RewardConfig
from magnified.metrics.planning import score_plans
from magnified.rl.rewards import (TERMS, Reward, RewardError, WaypointCosts, depth, nearness, per_waypoint,
                                  plan_log_error, register_term, token_rewards, waypoint_costs)
from tests.fixtures import (AgentSpec, constant_velocity_plan, lead_braking_scene, logged_plan, scene_offroad_at,
                            scene_with_overlap_at, straight_road_scene)


def _costs(overlap, offroad, valid=None, **kw):
    n = len(overlap)
    return WaypointCosts(overlap=np.array(overlap, np.int32), offroad=np.array(offroad, bool),
                         valid=np.ones(n, bool) if valid is None else np.array(valid, bool), **kw)


def test_default_reward_hand_worked():
    # r_t = -(1 - w_o) c_t - w_o I_t with w_o = 0.5
    terms = Reward(RewardConfig()).waypoint_rewards(_costs([0, 1, 2, 0], [0, 0, 1, 1]))
    np.testing.assert_allclose(terms.total, [0.0, -0.5, -1.5, -0.5])
    assert set(terms.terms) == {"overlap", "offroad"}
    np.testing.assert_allclose(terms.terms["overlap"], [0.0, -0.5, -1.0, 0.0])
    np.testing.assert_allclose(terms.terms["offroad"], [0.0, 0.0, -0.5, -0.5])
    w = Reward(RewardConfig(w_o=0.8)).waypoint_rewards(_costs([3], [1]))
    assert w.total[0] == pytest.approx(-(0.2 * 3 + 0.8))
    assert w.total.dtype == np.float32


def test_invalid_waypoints_get_zero():
    terms = Reward().waypoint_rewards(_costs([1, 1, 1], [1, 1, 1], valid=[True, False, True]))
    np.testing.assert_allclose(terms.total, [-1.0, 0.0, -1.0])


def test_unknown_term_is_an_error_when_built():
    with pytest.raises(RewardError, match="unknown reward term.*'overlapp'"):
        Reward(weights={"overlapp": 1.0})
    with pytest.raises(RewardError, match="already registered"):
        register_term("overlap", TERMS["overlap"])


def test_optional_terms_off_by_default_and_need_their_inputs():
    assert set(Reward().weights) == {"overlap", "offroad"}
    r = Reward(RewardConfig(comfort=0.1, progress=0.2, infeasibility=1.0))
    with pytest.raises(RewardError, match="jerk"):
        r.waypoint_rewards(_costs([0], [0]))
    terms = r.waypoint_rewards(_costs([0, 1], [0, 0], jerk=np.array([2.0, -4.0]), progress=np.array([5.0, 1.0]),
                                      infeasible=np.array([False, True])))
    np.testing.assert_allclose(terms.terms["comfort"], [-0.2, -0.4])
    np.testing.assert_allclose(terms.terms["progress"], [1.0, 0.2])
    np.testing.assert_allclose(terms.terms["infeasibility"], [0.0, -1.0])
    np.testing.assert_allclose(terms.total, np.sum(list(terms.terms.values()), axis=0))


def test_per_waypoint_takes_the_max_over_each_window():
    c = np.zeros(20, np.int32)
    c[4] = 1  # step 5: the last step of waypoint 0's window (0, 5]
    c[5] = 2  # step 6: the first step of waypoint 1's window
    c[17] = 3
    np.testing.assert_array_equal(per_waypoint(c, 5), [1, 2, 0, 3])
    with pytest.raises(ValueError, match="windows of 3"):
        per_waypoint(c, 3)


def test_waypoint_costs_from_fixture_scenes():
    scene = scene_with_overlap_at(t=7)  # first overlap at 10 Hz step 7 -> 2 Hz waypoint 1 (steps 6..10)
    costs = score_plans(scene.in_ego_frame(), logged_plan(scene)[None])
    wc = waypoint_costs(costs, 0, 5)
    assert wc.num_waypoints == 16 and np.flatnonzero(wc.overlap)[0] == 1 and not wc.offroad.any()
    scene = scene_offroad_at(t=11)  # 10 Hz step 11 -> waypoint 2
    costs = score_plans(scene.in_ego_frame(), logged_plan(scene)[None])
    wc = waypoint_costs(costs, 0, 5)
    assert np.flatnonzero(wc.offroad)[0] == 2 and wc.offroad[2:].all()


def test_waypoint_costs_fill_jerk_progress_and_infeasibility():
    scene = lead_braking_scene()
    ego = scene.in_ego_frame()
    plan = constant_velocity_plan(scene)
    costs = score_plans(ego, plan[None])
    wc = waypoint_costs(costs, 0, 5, plan_10hz=plan, route_xy=ego.route.xy, route_valid=ego.route.valid,
                        initial_speed=10.0)
    np.testing.assert_allclose(wc.jerk, 0.0, atol=1e-6)  # constant velocity
    np.testing.assert_allclose(wc.progress, 5.0, atol=1e-6)  # 10 m/s along a straight route, 0.5 s per waypoint
    assert not wc.infeasible.any()


def test_token_placement_hand_worked():
    # "1.0, 2.0 and 3.0, 4.0 and 5.0, 6.0" in 12 tokens; waypoints end on tokens 3, 7, 11.
    r = token_rewards(np.array([-0.5, 0.0, -1.5]), np.array([3, 7, 11]), 12, None, 1.0)
    expect = np.zeros(12, np.float32)
    expect[3], expect[11] = -0.5, -1.5
    np.testing.assert_array_equal(r, expect)
    assert r.dtype == np.float32


def test_parse_failure_penalty_on_the_failing_token():
    # Two waypoints parsed, parsing fails on token 9 of 10.
    r = token_rewards(np.array([-1.0, -0.5]), np.array([3, 7]), 10, 9, 2.0)
    expect = np.zeros(10)
    expect[3], expect[7], expect[9] = -1.0, -0.5, -2.0
    np.testing.assert_allclose(r, expect)
    # Failure before any waypoint (nothing parsed).
    np.testing.assert_allclose(token_rewards(np.zeros(0), np.zeros(0, int), 4, 0, 1.0), [-1.0, 0, 0, 0])


def test_sequence_level_puts_the_sum_on_the_last_token():
    r = token_rewards(np.array([-1.0, -0.5]), np.array([3, 7]), 10, 9, 2.0, level="sequence")
    expect = np.zeros(10)
    expect[-1] = -3.5
    np.testing.assert_allclose(r, expect)
    reward = Reward(RewardConfig(level="sequence", parse_failure_penalty=0.25))
    np.testing.assert_allclose(reward.token_rewards(np.array([-1.0]), np.array([2]), 5, 4), [0, 0, 0, 0, -1.25])


def test_token_rewards_reject_bad_indices():
    with pytest.raises(ValueError, match="outside an output of 4"):
        token_rewards(np.array([1.0]), np.array([4]), 4, None, 1.0)
    with pytest.raises(ValueError, match="2 waypoint rewards but 1"):
        token_rewards(np.array([1.0, 2.0]), np.array([1]), 4, None, 1.0)
    with pytest.raises(ValueError, match="failure token"):
        token_rewards(np.array([1.0]), np.array([1]), 4, 7, 1.0)


def test_parse_failure_is_charged_per_unwritten_waypoint():
    # Stopping after 2 of 16 waypoints must not be cheaper than writing the 14 it skipped.
    reward = Reward(RewardConfig(parse_failure_penalty=0.5))
    r = reward.token_rewards(np.array([0.0, 0.0]), np.array([3, 7]), 10, 9, missing_waypoints=14)
    assert r[9] == -7.0 and r.sum() == -7.0
    # A malformed plan that wrote every waypoint still pays the penalty once.
    r = reward.token_rewards(np.zeros(16), np.arange(16), 20, 19, missing_waypoints=0)
    assert r[19] == -0.5


def test_reward_scale_multiplies_every_reward_and_zero_is_the_no_reward_control():
    costs = _costs([0, 1, 2, 0], [0, 0, 1, 1])
    base = Reward(RewardConfig()).waypoint_rewards(costs)
    half = Reward(RewardConfig(scale=0.5)).waypoint_rewards(costs)
    np.testing.assert_allclose(half.total, 0.5 * base.total)
    assert base.total.min() < 0
    off = Reward(RewardConfig(scale=0.0))
    assert not off.waypoint_rewards(costs).total.any() and off.weights == {}
    # The parse-failure penalty is scaled too: with scale 0 a broken plan costs nothing.
    np.testing.assert_array_equal(off.token_rewards(np.zeros(2), np.array([3, 7]), 10, 9, missing_waypoints=14), 0.0)
    assert Reward(RewardConfig(scale=2.0)).token_rewards(np.zeros(1), np.array([1]), 4, 3)[3] == -2.0


def test_a_negative_reward_scale_is_an_error():
    from magnified.config import ConfigError

    with pytest.raises(ConfigError, match="reward.scale"):
        RewardConfig(scale=-1.0)


def test_nearness_is_one_at_contact_and_zero_from_the_margin():
    np.testing.assert_allclose(nearness(np.array([-0.3, 0.0, 0.25, 1.0, 3.0, np.inf, np.nan]), 1.0),
                               [1.0, 1.0, 0.75, 0.0, 0.0, 0.0, 0.0])


def test_near_miss_terms_from_a_scored_plan():
    # lane 0 at y = 0, its edge at y = -1.85; a car parked in lane 1 (y = 3.7) at x = 20; the ego 2 m wide
    scene = straight_road_scene(agents=(AgentSpec(x=20.0, y=3.7, length=4.5, width=2.0),)).in_ego_frame()
    plan = np.column_stack([np.linspace(0.5, 40.0, 80), np.full(80, -0.5)])  # (T, 2) 0.35 m inside the edge
    plan[:5, 1] = np.linspace(-0.1, -0.5, 5)  # (the first waypoint's steps turn across from y = 0)
    costs = score_plans(scene, plan[None])
    wc = waypoint_costs(costs, 0, 5)
    np.testing.assert_allclose(wc.edge_clearance[1:], 0.35, atol=1e-9)
    assert wc.edge_clearance[0] < 0.35
    beside = np.abs(np.linspace(0.5, 40.0, 80)[4::5] - 20.0) < 4.0  # waypoints level with the parked car
    assert np.allclose(wc.agent_clearance[beside], 3.7 + 0.5 - 2.0) and (wc.agent_clearance >= 2.2 - 1e-6).all()
    terms = Reward(RewardConfig(near_edge=0.2, near_agent=0.1, near_m=3.0)).waypoint_rewards(wc)
    np.testing.assert_allclose(terms.terms["near_edge"][1:], -0.2 * (1 - 0.35 / 3.0), rtol=1e-6)
    np.testing.assert_allclose(terms.terms["near_agent"][beside], -0.1 * (1 - 2.2 / 3.0), rtol=1e-6)
    assert (terms.terms["near_agent"][beside] < 0).all()
    with pytest.raises(RewardError, match="edge_clearance"):
        Reward(RewardConfig(near_edge=1.0)).waypoint_rewards(_costs([0], [0]))


def test_the_offroad_depth_term_grows_with_the_depth_past_the_edge():
    np.testing.assert_allclose(depth(np.array([0.5, 0.0, -1.0, -4.0, -30.0, np.inf, np.nan]), 10.0),
                               [0.0, 0.0, 0.1, 0.4, 1.0, 0.0, 0.0])
    # lane 0 at y = 0, its edge at y = -1.85; the ego 2 m wide: at y = -3.85 its box is 3 m past the edge, at -7.85 7 m
    scene = straight_road_scene().in_ego_frame()
    x = np.linspace(0.5, 40.0, 80)
    far = np.column_stack([x, np.where(np.arange(80) < 40, -3.85, -7.85)])
    wc = waypoint_costs(score_plans(scene, far[None]), 0, 5)
    assert wc.offroad[1:].all()
    reward = Reward(RewardConfig(offroad_depth=0.5, offroad_depth_m=10.0))
    terms = reward.waypoint_rewards(wc)
    np.testing.assert_allclose(terms.terms["offroad_depth"][1:7], -0.5 * 0.3, rtol=1e-6)
    np.testing.assert_allclose(terms.terms["offroad_depth"][9:], -0.5 * 0.7, rtol=1e-6)
    # the binary cost is the same at both depths; the depth cost is not, and the alternatives see it per step too
    steps = reward.step_rewards(score_plans(scene, far[None]))
    assert steps[0, 60] < steps[0, 20] < 0
    on_road = np.column_stack([x, np.zeros(80)])
    assert "offroad_depth" not in Reward(RewardConfig()).weights
    np.testing.assert_allclose(reward.waypoint_rewards(waypoint_costs(score_plans(scene, on_road[None]), 0, 5)).total, 0.0)


def test_the_imitation_term_prices_each_waypoints_distance_from_the_log():
    scene = straight_road_scene(ego_speed=10.0).in_ego_frame()  # the log: 10 m/s along y = 0
    log, ok = logged_plan(scene), np.ones(80, bool)
    wc = waypoint_costs(score_plans(scene, log[None]), 0, 5, log_error_10hz=plan_log_error(log, log, ok))
    np.testing.assert_allclose(wc.log_error, 0.0, atol=1e-9)
    # 1 m to the side for the first 40 steps (8 waypoints), then 6 m: 1/4 of the cost, then (clipped) all of it
    plan = log + np.where(np.arange(80)[:, None] < 40, [0.0, 1.0], [0.0, 6.0])
    wc = waypoint_costs(score_plans(scene, plan[None]), 0, 5, log_error_10hz=plan_log_error(plan, log, ok))
    np.testing.assert_allclose(wc.log_error, np.where(np.arange(16) < 8, 1.0, 6.0), atol=1e-9)
    terms = Reward(RewardConfig(imitation=0.2, imitation_m=4.0)).waypoint_rewards(wc)
    np.testing.assert_allclose(terms.terms["imitation"], np.where(np.arange(16) < 8, -0.05, -0.2), rtol=1e-6)
    assert np.isnan(plan_log_error(log[:3], log[:3], np.array([True, False, True]))[1])  # no log: no cost
    with pytest.raises(RewardError, match="log_error"):
        Reward(RewardConfig(imitation=0.2)).waypoint_rewards(_costs([0], [0]))


def test_safety_zero_leaves_only_the_optional_terms():
    r = Reward(RewardConfig(safety=0.0, imitation=0.1))
    assert set(r.weights) == {"imitation"}
    terms = r.waypoint_rewards(_costs([2, 0], [1, 1], log_error=np.array([5.0, np.nan])))
    np.testing.assert_allclose(terms.total, [-0.05, 0.0])
    assert Reward(RewardConfig(safety=2.0)).weights == {"overlap": 1.0, "offroad": 1.0}
