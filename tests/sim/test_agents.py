"""Sim agents: IDM brakes behind a stopped (or stopping) ego and never passes through it; log replay does."""
import numpy as np
import pytest

from magnified.metrics.geometry import box_corners, boxes_overlap
from sim import simulator
from sim.agents import IDM_MIN_GAP, idm_accel, idm_init
from tests.fixtures import EGO_LENGTH, AgentSpec, braking_profile, straight_road_scene


def _run_with_logged_ego(scene, agents):
    """Simulate all 80 steps with the ego on its log; returns the final state."""
    st = simulator.reset(scene, agents)
    log = st.log.tracks
    for t in range(st.start + 1, st.end + 1):
        pose = np.array([log.x[0, t], log.y[0, t], log.heading[0, t], np.hypot(log.vx[0, t], log.vy[0, t])])
        st = simulator.step(st, pose)
    return st


def _overlaps(st, row):
    """(H,) whether object `row` overlaps the ego at each simulated step."""
    xy, heading, valid = simulator.executed(st)
    sl = slice(st.start + 1, st.end + 1)
    ego = box_corners(xy[0, :, 0], xy[0, :, 1], heading[0], st.length[0, sl], st.width[0, sl])
    other = box_corners(xy[row, :, 0], xy[row, :, 1], heading[row], st.length[row, sl], st.width[row, sl])
    return boxes_overlap(ego, other) & valid[row]


def test_idm_accel_formula():
    assert idm_accel(np.array([10.0]), np.array([20.0]), np.array([np.inf]), np.array([0.0]))[0] == pytest.approx(1.875)
    # s* = 2 + 10 * 2 + 0 = 22 m at equal speeds: 2 * (1 - 1/16 - (22/20)^2)
    a = idm_accel(np.array([10.0]), np.array([20.0]), np.array([20.0]), np.array([10.0]))[0]
    assert a == pytest.approx(2.0 * (1 - 1 / 16 - 1.21))


def test_idm_stops_behind_a_stopped_ego_where_the_log_drives_through_it():
    follower = AgentSpec(x=-40.0, y=0.0, speed=12.0)  # logged straight through the parked ego
    scene = straight_road_scene(ego_speed=0.0, agents=(follower,))
    assert _overlaps(_run_with_logged_ego(scene, "log"), 1).any()  # log replay: it passes through
    st = _run_with_logged_ego(scene, "idm")
    assert not _overlaps(st, 1).any()
    xy, _, _ = simulator.executed(st)
    front = xy[1, :, 0] + follower.length / 2
    assert np.all(front < -EGO_LENGTH / 2)  # never past the ego's rear bumper
    gap = -EGO_LENGTH / 2 - front[-1]
    assert IDM_MIN_GAP < gap < 2 * IDM_MIN_GAP  # closing in on s0 behind, from above
    speed = np.hypot(st.vx[1, st.start + 1:], st.vy[1, st.start + 1:])
    assert np.all(np.diff(speed) < 0) and speed[-1] < 0.6  # braking all the way down


def test_idm_brakes_behind_a_braking_ego_and_never_overlaps():
    ego_x = braking_profile(10.0, 1.0, 6.0)  # the ego brakes hard after 1 s
    follower = AgentSpec(x=-12.0, y=0.0, speed=10.0)
    scene = straight_road_scene(ego_xy=np.stack([ego_x, np.zeros_like(ego_x)], 1), agents=(follower,))
    assert _overlaps(_run_with_logged_ego(scene, "log"), 1).any()
    st = _run_with_logged_ego(scene, "idm")
    assert not _overlaps(st, 1).any()
    speed = np.hypot(st.vx[1, st.start + 1:], st.vy[1, st.start + 1:])
    assert speed.min() < 1.0 and speed.max() <= 10.0 + 1e-9


def test_idm_free_road_agent_keeps_its_logged_speed_and_path():
    scene = straight_road_scene(agents=(AgentSpec(x=20.0, y=3.7, speed=10.0),))
    st = _run_with_logged_ego(scene, "idm")
    xy, heading, valid = simulator.executed(st)
    assert valid[1].all()
    np.testing.assert_allclose(xy[1], st.log.tracks.xy[1, st.start + 1:st.end + 1], atol=1e-6)
    np.testing.assert_allclose(heading[1], 0.0, atol=1e-9)


def test_agent_in_the_next_lane_is_not_led_by_the_stopped_ego():
    passer = AgentSpec(x=-40.0, y=3.7, speed=12.0)
    st = _run_with_logged_ego(straight_road_scene(ego_speed=0.0, agents=(passer,)), "idm")
    np.testing.assert_allclose(np.hypot(st.vx[1, st.start + 1:], st.vy[1, st.start + 1:]), 12.0, atol=1e-9)


def test_slow_agents_stay_static_and_late_agents_are_replayed():
    scene = straight_road_scene(agents=(AgentSpec(x=30.0, y=3.7, speed=0.5),
                                        AgentSpec(x=60.0, y=3.7, speed=5.0, valid_from=30)))
    state = idm_init(scene)
    assert state.static.tolist() == [False, True, False]
    assert state.controlled.tolist() == [False, False, False]  # the ego is never controlled; agent 2 is absent at t0
    st = _run_with_logged_ego(scene, "idm")
    xy, _, valid = simulator.executed(st)
    np.testing.assert_allclose(xy[1, :, 0], 30.0)
    np.testing.assert_array_equal(valid[2], scene.tracks.valid[2, st.start + 1:st.end + 1])
    ok = valid[2]
    np.testing.assert_allclose(xy[2][ok], scene.tracks.xy[2, st.start + 1:st.end + 1][ok])
