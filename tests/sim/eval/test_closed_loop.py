"""Closed loop vs open loop: the log replays exactly, constant velocity hits a braking lead, K = 80 is open loop."""
import dataclasses

import numpy as np
import pytest

from magnified.config import load_config
from sim.eval.closed_loop import EvalSettings, evaluate_batch
from sim.eval.results import summarize
from sim.eval.highway_live import evaluate_highway
from sim.eval.baselines import make_planner
from tests.fixtures import EGO_LENGTH, AgentSpec, lead_braking_scene, scene_offroad_at, straight_road_scene

CFG = load_config()
ZERO_KEYS = ("ade_3s", "ade_5s", "ade_8s", "fde_3s", "fde_5s", "fde_8s", "overlap_rate", "overlap_count",
             "offroad_rate", "kinematic_infeasibility_rate", "parse_failure_rate")


def _scenes():
    """Fixture scenes with moving traffic in both lanes, a braking lead, a curved world placement, and,
    when the synthetic generator is present, a few of its scenes."""
    scenes = [
        lead_braking_scene(),
        straight_road_scene(agents=(AgentSpec(x=25.0, y=3.7, speed=8.0), AgentSpec(x=-20.0, y=3.7, speed=12.0),
                                    AgentSpec(x=40.0, y=0.0, speed=12.0)), yaw=2.0, origin=(-300.0, 40.0),
                            scenario_id="traffic"),
    ]
    try:
        from sim.scenes.synthetic.generate import generate_scenes
    except ImportError:
        return scenes
    return scenes + list(generate_scenes(4, seed=1))  # index 1 has a tight low-speed curve


@pytest.mark.parametrize("agents", ["log", "idm"])
@pytest.mark.parametrize("dynamics", ["waypoint", "bicycle"])
def test_log_policy_has_zero_divergence_no_overlap_no_offroad(agents, dynamics):
    results, _ = evaluate_batch(_scenes(), make_planner("log", CFG), EvalSettings(5, agents, dynamics))
    # The bicycle clips the log's own sharpest low-speed turns (curvature > 0.3 1/m between two logged
    # points), so it stays within centimetres of the log rather than on it; such cm-level corrections
    # at walking pace can trip the finite-difference kinematic check, so that key is waypoint-only.
    tol = 1e-9 if dynamics == "waypoint" else 0.05
    keys = ZERO_KEYS if dynamics == "waypoint" else tuple(k for k in ZERO_KEYS if k != "kinematic_infeasibility_rate")
    for r in results:
        ok = r.log_divergence_valid
        assert ok.all()
        assert np.abs(r.log_divergence[ok]).max() < tol
        for key in keys:
            assert r.closed_loop[key] == pytest.approx(0.0, abs=tol), (r.scenario_id, key)
        for key in ZERO_KEYS:
            assert r.open_loop[key] == pytest.approx(0.0, abs=1e-9), (r.scenario_id, key)
    s = summarize(results)
    assert s.closed_loop["route_progress"] == pytest.approx(1.0, abs=1e-3)
    assert max(v for v in s.compounding["log_divergence_by_time"]) < tol


def _expected_cv_overlap_step(scene) -> int:
    """First future step where the constant-velocity ego's box meets the logged lead's (same lane, 1-D)."""
    t0, v = scene.current_time_index, float(scene.tracks.speed[0, scene.current_time_index])
    reach = 0.5 * (EGO_LENGTH + float(scene.tracks.length[1, t0]))
    for k in range(1, 81):
        if scene.tracks.x[1, t0 + k] - v * 0.1 * k < reach - 1e-6:
            return k
    raise AssertionError("the fixture never overlaps")


@pytest.mark.parametrize("replan_every", [1, 5, 80])
def test_constant_velocity_runs_into_the_braking_lead_at_the_expected_step(replan_every):
    scene = lead_braking_scene()
    expected = _expected_cv_overlap_step(scene)
    (r,), _ = evaluate_batch([scene], make_planner("constant_velocity", CFG), EvalSettings(replan_every, "log"))
    first = int(np.flatnonzero(r.overlap_by_step)[0]) + 1
    assert first == expected
    assert r.to_json()["first_overlap_step"] == expected
    assert r.closed_loop["overlap_rate"] == 1.0 and r.open_loop["overlap_rate"] == 1.0
    assert r.num_replans == -(-80 // replan_every)
    # IDM agents do not follow the log's braking, so the same ego never reaches the lead.
    (r_idm,), _ = evaluate_batch([scene], make_planner("constant_velocity", CFG), EvalSettings(replan_every, "idm"))
    assert r_idm.closed_loop["overlap_rate"] == 0.0


@pytest.mark.parametrize("policy", ["log", "constant_velocity"])
def test_replanning_every_80_steps_equals_open_loop(policy):
    scenes = _scenes() + [scene_offroad_at(t=30)]
    results, _ = evaluate_batch(scenes, make_planner(policy, CFG), EvalSettings(80, "log"))
    for r in results:
        assert r.num_replans == 1
        assert r.closed_loop.keys() == r.open_loop.keys()
        for key, value in r.open_loop.items():
            assert r.closed_loop[key] == pytest.approx(value, abs=1e-9), (r.scenario_id, key)
        np.testing.assert_allclose(r.log_divergence, r.open_loop_error, atol=1e-9)
    s = summarize(results)
    assert s.open_loop == pytest.approx(s.closed_loop)
    if policy == "constant_velocity":
        assert s.open_loop["offroad_rate"] > 0 and s.open_loop["overlap_rate"] > 0  # the check can fail


def test_errors_compound_in_closed_loop_only():
    """A planner that drifts 1 m/s sideways on top of constant velocity: its t0 plan is off by 8 m
    at 8 s, but re-planned from its own drifted, rotated pose the executed path is off by more."""
    class Drift:
        uses_log = False
        cfg = CFG

        def plan(self, scenes, generator=None):  # the Planner protocol
            out = make_planner("constant_velocity", CFG).plan(scenes)
            return [dataclasses.replace(p, xy=p.xy + np.stack([np.zeros(len(p.xy)), (np.arange(len(p.xy)) + 1) / p.hz], -1))
                    for p in out]

    scene = straight_road_scene(ego_speed=10.0, num_lanes=3)
    (r,), _ = evaluate_batch([scene], Drift(), EvalSettings(5, "log"))
    assert r.open_loop_error[-1] == pytest.approx(8.0, abs=1e-6)
    np.testing.assert_allclose(r.log_divergence[:5], r.open_loop_error[:5], atol=1e-9)  # same plan until the re-plan
    assert r.log_divergence[-1] > 1.5 * r.open_loop_error[-1]


def test_live_highway_log_policy_replays_its_recording():
    settings = EvalSettings(replan_every=5, horizon_steps=20)
    results, timing = evaluate_highway("highway-v0", 1, make_planner("log", CFG), settings)
    (r,) = results
    assert r.log_divergence.shape == (20,) and np.abs(r.log_divergence).max() < 1e-6
    assert r.closed_loop["overlap_rate"] == 0.0 and not r.closed_loop["highway_crashed"]
    assert timing.policy_calls == 4
    cv, _ = evaluate_highway("highway-v0", 1, make_planner("constant_velocity", CFG), settings)
    assert cv[0].closed_loop.keys() >= set(ZERO_KEYS)
