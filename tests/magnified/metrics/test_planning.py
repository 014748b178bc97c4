"""Tests for magnified.metrics.planning: shapely cross-checks, fixture scenes with known answers, ADE/FDE, aggregates."""
import dataclasses

import numpy as np
import pytest
import shapely

from magnified.metrics import planning as metrics
from magnified.metrics.edges import EdgeIndex
from magnified.metrics.geometry import box_corners, plan_headings
from magnified.metrics.planning import (METRIC_KEYS, ade_fde, aggregate, offroad, overlap_counts, road_edge_index, route_progress, scene_metrics, score_plans, score_plans_against)
from magnified.metrics.masked import Masked
from magnified.metrics.kinematics import kinematic_flags, kinematic_infeasibility
from magnified.types.roadgraph import FeatureKind, Roadgraph
from tests.fixtures import (DT, EGO_LENGTH, EGO_WIDTH, constant_velocity_plan, convex_polygon, ring_segments,
                            lead_braking_scene, logged_plan, scene_offroad_at, scene_with_overlap_at,
                            straight_road_scene)


def _random_plans(rng: np.random.Generator, k: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Smooth random plans (k, t, 2) from the origin and their tangent headings (k, t)."""
    speed = rng.uniform(0.0, 12.0, (k, 1))
    yaw_rate = rng.uniform(-0.3, 0.3, (k, 1))
    yaw = yaw_rate * np.arange(1, t + 1) * DT  # (k, t)
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], -1) * speed[..., None] * DT, axis=1)  # (k, t, 2)
    return xy, plan_headings(xy, 0.0)


def test_overlap_counts_match_shapely_on_random_plans():
    rng = np.random.default_rng(10)
    k, t, a = 200, 20, 8
    xy, heading = _random_plans(rng, k, t)
    ego = box_corners(xy[..., 0], xy[..., 1], heading, 4.8, 2.0)  # (K, T, 4, 2)
    # Agents scattered around each plan so that overlaps are common.
    ax = xy[:, None, :, 0] + rng.uniform(-6, 6, (k, a, 1))
    ay = xy[:, None, :, 1] + rng.uniform(-4, 4, (k, a, 1))
    agents = box_corners(ax, ay, rng.uniform(-np.pi, np.pi, (k, a, 1)), rng.uniform(1, 5, (k, a, 1)),
                         rng.uniform(0.5, 2.5, (k, a, 1)))  # (K, A, T, 4, 2)
    valid = rng.random((k, a, t)) < 0.8
    ours = overlap_counts(ego, agents, valid)  # (K, T)
    hit = shapely.relate_pattern(shapely.polygons(np.broadcast_to(ego[:, None], agents.shape).reshape(-1, 4, 2)),
                                 shapely.polygons(agents.reshape(-1, 4, 2)), "T********").reshape(k, a, t)
    ref = (hit & valid).sum(axis=1)
    assert ref.sum() > 1000
    np.testing.assert_array_equal(ours, ref)
    # Agents shared by the batch (A, T, 4, 2) give the same as repeating them.
    np.testing.assert_array_equal(overlap_counts(ego[:3], agents[0], valid[0]),
                                  overlap_counts(ego[:3], np.broadcast_to(agents[0], (3,) + agents.shape[1:]),
                                                 np.broadcast_to(valid[0], (3,) + valid.shape[1:])))


def test_offroad_matches_corner_containment_in_convex_areas():
    rng = np.random.default_rng(11)
    k, t = 200, 20
    for trial in range(4):
        verts = convex_polygon(rng, int(rng.integers(4, 14)), 25.0)
        poly = shapely.Polygon(verts)
        xy, heading = _random_plans(rng, k // 4, t)
        xy = xy + rng.uniform(-10, 10, (k // 4, 1, 2))
        ego = box_corners(xy[..., 0], xy[..., 1], heading, 4.8, 2.0)
        off, ok = offroad(ego, ring_segments(verts))
        inside = shapely.covers(poly, shapely.points(ego.reshape(-1, 2))).reshape(ego.shape[:-1])  # (K, T, 4)
        assert ok.all()
        np.testing.assert_array_equal(off, ~inside.all(-1))
        assert 0 < off.sum() < off.size
        flipped, _ = offroad(ego, ring_segments(verts)[:, ::-1])
        # Reversed edges: a step is off-road exactly when some corner is strictly inside.
        strictly_in = shapely.contains_properly(poly, shapely.points(ego.reshape(-1, 2))).reshape(ego.shape[:-1])
        np.testing.assert_array_equal(flipped, strictly_in.any(-1))


def test_non_finite_plan_steps_score_nothing():
    ego = box_corners(np.array([[0.0, np.nan]]), 0.0, 0.0, 4.0, 2.0)  # (1, 2, 4, 2)
    agents = box_corners(np.zeros((1, 2)), 0.0, 0.0, 4.0, 2.0)  # (1, 2, 4, 2)
    assert overlap_counts(ego, agents, np.ones((1, 2), bool)).tolist() == [[1, 0]]
    off, _ = offroad(ego, np.array([[[-10.0, -5.0], [10.0, -5.0]]]))
    assert off.tolist() == [[False, False]]


def test_offroad_without_road_edges_is_invalid():
    v = offroad(np.zeros((2, 3, 4, 2)), np.zeros((0, 2, 2)))
    assert v.value.shape == (2, 3) and not v.value.any() and not v.valid.any()


@pytest.mark.parametrize("t", [1, 3, 17])
@pytest.mark.parametrize("yaw,origin", [(0.0, (0.0, 0.0)), (2.1, (350.0, -40.0))])
def test_fixture_overlap_first_at_known_step(t, yaw, origin):
    scene = scene_with_overlap_at(t=t, yaw=yaw, origin=origin)
    costs = score_plans(scene.in_ego_frame(), logged_plan(scene)[None])
    assert np.flatnonzero(costs.overlap[0])[0] == t - 1  # step t is index t - 1
    assert costs.overlap.max() == 1 and not costs.offroad.any() and costs.offroad_valid.all()


@pytest.mark.parametrize("t", [1, 5, 40])
@pytest.mark.parametrize("yaw,origin", [(0.0, (0.0, 0.0)), (-0.8, (12.0, 900.0))])
def test_fixture_offroad_first_at_known_step(t, yaw, origin):
    scene = scene_offroad_at(t=t, yaw=yaw, origin=origin)
    costs = score_plans(scene.in_ego_frame(), logged_plan(scene)[None])
    assert np.flatnonzero(costs.offroad[0])[0] == t - 1
    assert costs.offroad[0, t - 1:].all() and not costs.overlap.any()


def test_flipping_every_road_edge_flips_offroad():
    scene = straight_road_scene()
    costs = score_plans(scene.in_ego_frame(), logged_plan(scene)[None])
    assert not costs.offroad.any()
    flipped = tuple(dataclasses.replace(f, points=f.points[::-1]) if f.kind == FeatureKind.ROAD_EDGE else f
                    for f in scene.roadgraph.features)
    costs_f = score_plans(dataclasses.replace(scene, roadgraph=Roadgraph(flipped)).in_ego_frame(),
                          logged_plan(scene)[None])
    assert costs_f.offroad.all()


def test_road_edge_index_is_built_once_per_roadgraph_and_scores_the_same(monkeypatch):
    built = []

    class CountedIndex(EdgeIndex):
        def __init__(self, segments):
            built.append(len(segments))
            super().__init__(segments)

    monkeypatch.setattr(metrics, "EdgeIndex", CountedIndex)
    scene = scene_offroad_at(t=30).in_ego_frame()
    rg = scene.roadgraph
    for _ in range(3):
        score_plans(scene, logged_plan(scene)[None])
    assert len(built) == 1  # score_plans built the road-edge index once, then reused it
    index = road_edge_index(rg)
    assert isinstance(index, EdgeIndex) and road_edge_index(rg) is index  # cached on the roadgraph
    np.testing.assert_array_equal(index.segments, rg.segments(FeatureKind.ROAD_EDGE))
    rng = np.random.default_rng(12)
    plans = logged_plan(scene)[None] + rng.normal(0, 1.5, (8, 80, 2)).cumsum(1) * 0.2  # (8, T, 2)
    ego = box_corners(plans[..., 0], plans[..., 1], plan_headings(plans, 0.0), EGO_LENGTH, EGO_WIDTH)
    by_index, by_segments = offroad(ego, index), offroad(ego, rg.segments(FeatureKind.ROAD_EDGE))
    np.testing.assert_array_equal(by_index.value, by_segments.value)
    assert by_index.valid.all() and 0 < by_index.value.sum() < by_index.value.size
    costs = score_plans(scene, plans)
    assert len(built) == 1
    flipped = tuple(dataclasses.replace(f, points=f.points[::-1]) if f.kind == FeatureKind.ROAD_EDGE else f
                    for f in rg.features)
    assert road_edge_index(Roadgraph(flipped)) is not index  # another roadgraph, another index
    no_edges = Roadgraph(tuple(f for f in rg.features if f.kind != FeatureKind.ROAD_EDGE))
    assert road_edge_index(no_edges) is None and not offroad(ego, None).valid.any()
    np.testing.assert_array_equal(costs.offroad[0], offroad(ego[:1], rg.segments(FeatureKind.ROAD_EDGE)).value[0])


def test_invalid_steps_do_not_bend_the_last_valid_heading():
    scene = straight_road_scene()
    ego = scene.in_ego_frame()
    plan = logged_plan(scene)
    garbage = plan.copy()
    garbage[40:] = 0.0  # e.g. unparsed waypoints left at zero
    valid = np.arange(80) < 40
    a = score_plans(ego, plan[None], plan_valid=valid[None])
    b = score_plans(ego, garbage[None], plan_valid=valid[None])
    np.testing.assert_allclose(a.heading[0, :40], b.heading[0, :40], atol=1e-12)
    assert not b.offroad.any() and not b.overlap[0, 40:].any() and not b.valid[0, 40:].any()


def test_lead_braking_log_is_clear_and_constant_velocity_hits_the_lead():
    scene = lead_braking_scene()
    ego = scene.in_ego_frame()
    costs = score_plans(ego, np.stack([logged_plan(scene), constant_velocity_plan(scene)]))
    assert not costs.overlap[0].any()
    # Independent 1-D answer: same lane, aligned boxes overlap when centres are closer than half the lengths.
    lead_x = ego.tracks.x[1, 11:91]
    cv_x = constant_velocity_plan(scene)[:, 0]
    ref = np.abs(lead_x - cv_x) < (EGO_LENGTH + 4.5) / 2
    np.testing.assert_array_equal(costs.overlap[1].astype(bool), ref)
    assert ref.any()


def test_ade_fde_hand_values_and_masks():
    t = 80
    log = np.stack([np.arange(1, t + 1) * 1.0, np.zeros(t)], -1)[None]  # (1, T, 2)
    plan = log + np.array([0.0, 2.0])
    plan[0, 49] += [0.0, 4.0]  # step 50 (5 s) is 6 m off
    valid = np.ones((1, t), bool)
    valid[0, 29] = False  # no log at 3 s
    out = ade_fde(plan, log, valid)
    assert set(out) == {"ade_3s", "ade_5s", "ade_8s", "fde_3s", "fde_5s", "fde_8s"}
    assert out["ade_3s"].value[0] == pytest.approx(2.0) and out["ade_3s"].valid[0]
    assert not out["fde_3s"].valid[0]
    assert out["fde_5s"].value[0] == pytest.approx(6.0)
    assert out["ade_5s"].value[0] == pytest.approx((48 * 2.0 + 6.0) / 49)
    assert out["fde_8s"].value[0] == pytest.approx(2.0)
    short = ade_fde(plan[:, :40], log[:, :40], valid[:, :40])
    assert short["ade_3s"].valid[0] and not short["ade_5s"].valid[0] and not short["fde_8s"].valid[0]


def test_route_progress_ratio_and_validity():
    route = np.stack([np.arange(0, 100.0), np.zeros(100)], 1)
    rv = np.ones(100, bool)
    log = np.stack([np.linspace(1, 40, 80), np.zeros(80)], 1)[None]
    plan = np.stack([np.linspace(0.5, 20, 80), np.full(80, 1.0)], 1)[None]
    p = route_progress(plan, route, rv, log, np.ones((1, 80), bool))
    assert p.valid[0] and p.value[0] == pytest.approx(0.5)
    stopped = route_progress(plan, route, rv, np.zeros((1, 80, 2)) + 0.5, np.ones((1, 80), bool))
    assert not stopped.valid[0]
    # Past the route's end progress keeps counting along its last direction.
    far = route_progress(np.array([[[198.0, 0.0]]]), route, rv, np.array([[[99.0, 0.0]]]), np.ones((1, 1), bool))
    assert far.value[0] == pytest.approx(2.0)


def test_kinematic_infeasibility_waymax_bounds():
    k = np.arange(1, 81) * DT
    straight = np.stack([10 * k, 0 * k], -1)
    jump = straight.copy()
    jump[40:] += 2.0 * np.array([1.0, 0.0])  # 20 m/s for one step: |accel| = 100 m/s^2

    def circle(radius, speed):
        ang = speed * k / radius
        return np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang))], -1)

    plans = np.stack([straight, jump, circle(2.0, 5.0), circle(5.0, 5.0), np.zeros((80, 2))])
    bad, ok = kinematic_infeasibility(plans, DT, initial_speed=[10, 10, 5, 5, 0])
    assert ok.all()
    assert bad.tolist() == [False, True, True, False, False]
    # Without an initial speed, the first step's acceleration is not judged.
    assert not kinematic_infeasibility(straight[None], DT).value[0]
    assert kinematic_infeasibility(straight[None], DT, initial_speed=[0.0]).value[0]


def test_kinematics_of_upsampled_plans_use_the_written_rate():
    # 2 Hz waypoints braking at 2.5 m/s^2 from 10 m/s to a stop, upsampled linearly to 10 Hz.
    tw = np.minimum(np.arange(1, 17) * 0.5, 4.0)
    xw = 10 * tw - 0.5 * 2.5 * tw**2
    t10 = np.arange(1, 81) * DT
    x10 = np.interp(t10, np.concatenate([[0.0], tw]), np.concatenate([[0.0], xw]))
    plan = np.stack([x10, np.zeros(80)], -1)[None]
    # At 10 Hz the speed jumps by 1.25 m/s at every waypoint: an apparent 12.5 m/s^2 spike.
    assert kinematic_infeasibility(plan, DT, initial_speed=[10.0], window_steps=1).value[0]
    assert not kinematic_infeasibility(plan, DT, initial_speed=[10.0], window_steps=5).value[0]
    hard = np.stack([np.arange(1, 81) * DT * 10.0, np.zeros(80)], -1)[None]
    hard[0, 40:] -= np.array([4.0, 0.0])  # waypoint 9 (steps 41-45) 4 m short: -16 then +16 m/s^2
    flags, _ = kinematic_flags(hard, DT, initial_speed=[10.0], window_steps=5)
    assert flags[0, 40:50].all() and not flags[0, :40].any() and not flags[0, 50:].any()
    masked = np.ones((1, 80), bool)
    masked[0, 38:] = False
    assert not kinematic_flags(hard, DT, initial_speed=[10.0], window_steps=5, plan_valid=masked).value.any()


def test_score_plans_against_masks_invalid_steps():
    xy = np.zeros((1, 5, 2))
    agents = box_corners(np.zeros((1, 5)), 0.0, 0.0, 4.0, 2.0)
    ego_valid = np.array([[True, True, False, False, True]])
    c = score_plans_against(xy, np.zeros((1, 5)), (4.0, 2.0), agents, np.ones((1, 5), bool),
                            np.zeros((0, 2, 2)), ego_valid)
    assert c.overlap.tolist() == [[1, 1, 0, 0, 1]]
    assert not c.offroad_valid.any()
    c.validate()


def _record(**kw):
    rec = {}
    for key in METRIC_KEYS:
        rec[key], rec[key + "_valid"] = kw.get(key, (0.0, True))
    return rec


def test_aggregate_has_design_keys_and_means_over_valid():
    recs = [_record(overlap_rate=(1.0, True), overlap_count=(4.0, True), route_progress=(0.5, True)),
            _record(overlap_rate=(0.0, True), overlap_count=(0.0, True), route_progress=(9.0, False)),
            _record(overlap_rate=(0.0, True), overlap_count=(2.0, True), route_progress=(1.0, True),
                    fde_8s=(3.0, False))]
    m = aggregate(recs)
    assert tuple(m) == METRIC_KEYS
    assert m["overlap_rate"] == pytest.approx(1 / 3)
    assert m["overlap_count"] == pytest.approx(2.0)
    assert m["route_progress"] == pytest.approx(0.75)
    cols = {k: np.array([r[k] for r in recs]) for k in recs[0]}
    assert aggregate(cols) == m
    assert aggregate([_record(ade_3s=(1.0, False))])["ade_3s"] is None


def test_scene_metrics_record_on_fixtures():
    scene = scene_with_overlap_at(t=4)
    ego = scene.in_ego_frame()
    rec = scene_metrics(ego, logged_plan(scene))
    assert rec["overlap_rate"] == 1.0 and rec["overlap_count"] > 0 and rec["offroad_rate"] == 0.0
    assert rec["ade_8s"] == pytest.approx(0.0, abs=1e-9) and rec["route_progress"] == pytest.approx(1.0)
    assert rec["kinematic_infeasibility_rate"] == 0.0 and rec["parse_failure_rate"] == 0.0
    half = logged_plan(scene) * 0.5
    rec2 = scene_metrics(ego, half, parse_failed=True)
    assert rec2["route_progress"] == pytest.approx(0.5, abs=0.02) and rec2["parse_failure_rate"] == 1.0
    assert set(aggregate([rec, rec2])) == set(METRIC_KEYS)


def test_masked_unpacks():
    v, ok = Masked(np.ones(2), np.array([True, False]))
    assert v.tolist() == [1.0, 1.0] and ok.tolist() == [True, False]


def test_logged_sdc_is_clear_in_every_synthetic_scene():
    from sim.scenes.synthetic.generate import generate_scenes

    for scene in generate_scenes(num_scenes=24, seed=0):
        ego = scene.in_ego_frame()
        t0 = ego.current_time_index
        future = ego.sdc_xy[t0 + 1:]
        costs = score_plans(ego, future[None], plan_valid=ego.tracks.valid[ego.sdc_index, t0 + 1:][None])
        assert not costs.overlap.any(), f"{scene.scenario_id}: logged SDC overlaps at {np.flatnonzero(costs.overlap[0])}"
        assert not costs.offroad.any(), f"{scene.scenario_id}: logged SDC off-road at {np.flatnonzero(costs.offroad[0])}"
