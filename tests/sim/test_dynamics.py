"""Ego dynamics: the waypoint follower is exact; the bicycle reproduces feasible plans and clips infeasible ones."""
import numpy as np
import pytest

from sim.dynamics import DYNAMICS, MAX_ACCEL, MAX_CURVATURE, bicycle, get_dynamics, waypoint

DT = 0.1
T = np.arange(1, 81) * DT  # (80,) [s]


def _circle(radius=20.0, speed=10.0):
    th = speed * T / radius
    return np.stack([radius * np.sin(th), radius - radius * np.cos(th)], -1)[None]  # (1, 80, 2), starts heading +x


def test_registry():
    assert set(DYNAMICS) == {"waypoint", "bicycle"}
    with pytest.raises(ValueError, match="unknown ego dynamics"):
        get_dynamics("teleport")


def test_waypoint_follows_plan_exactly_and_holds_heading_through_a_stop():
    plan = np.stack([np.minimum(T, 4.0) * 5.0, np.zeros_like(T)], -1)[None]  # 5 m/s, stopped after 4 s
    r = waypoint(plan, np.array([[0.0, 0.0, 0.0, 5.0]]), DT)
    np.testing.assert_array_equal(r.xy, plan)
    np.testing.assert_allclose(r.speed[0, :40], 5.0)
    np.testing.assert_allclose(r.speed[0, 41:], 0.0)
    np.testing.assert_allclose(r.heading, 0.0)
    # A plan along -y keeps heading -pi/2 after stopping.
    plan2 = np.stack([np.zeros_like(T), -np.minimum(T, 2.0) * 5.0], -1)[None]
    r2 = waypoint(plan2, np.array([[0.0, 0.0, -np.pi / 2, 5.0]]), DT)
    np.testing.assert_allclose(r2.heading, -np.pi / 2)


def test_bicycle_reproduces_a_feasible_arc():
    plan = _circle()  # curvature 0.05 1/m at constant 10 m/s
    r = bicycle(plan, np.array([[0.0, 0.0, 0.0, 10.0]]), DT)
    np.testing.assert_allclose(r.xy, plan, atol=1e-9)
    np.testing.assert_allclose(r.curvature, 0.05, atol=1e-9)
    np.testing.assert_allclose(r.speed, 10.0, atol=1e-9)
    np.testing.assert_allclose(r.heading[0, -1], np.mod(10.0 * 8.0 / 20.0 + np.pi, 2 * np.pi) - np.pi, atol=1e-9)


def test_bicycle_clips_acceleration_of_an_infeasible_plan():
    plan = np.stack([30.0 * T, np.zeros_like(T)], -1)[None]  # asks for 10 -> 30 m/s at once
    r = bicycle(plan, np.array([[0.0, 0.0, 0.0, 10.0]]), DT)
    assert np.all(np.abs(r.accel) <= MAX_ACCEL + 1e-9)
    np.testing.assert_allclose(r.accel[0, :10], MAX_ACCEL)
    np.testing.assert_allclose(r.speed[0, 9], 16.0)  # 1 s at the limit
    assert np.linalg.norm(r.xy[0, 9] - plan[0, 9]) > 10.0  # fell behind the plan
    assert np.all(np.isfinite(r.xy))


def test_bicycle_clips_curvature_and_then_rejoins():
    plan = np.stack([10.0 * T, np.full_like(T, 5.0)], -1)[None]  # a 5 m sideways jump in one step
    r = bicycle(plan, np.array([[0.0, 0.0, 0.0, 10.0]]), DT)
    assert np.all(np.abs(r.curvature) <= MAX_CURVATURE + 1e-12)
    assert r.curvature[0, 0] == pytest.approx(MAX_CURVATURE)
    assert abs(r.xy[0, 0, 1] - 5.0) > 4.0  # could not make the jump
    assert np.linalg.norm(r.xy[0, -1] - plan[0, -1]) < 0.5  # but catches up by the end
    # The waypoint follower would have jumped: its curvature is far past the bound.
    assert np.abs(waypoint(plan, np.array([[0.0, 0.0, 0.0, 10.0]]), DT).curvature).max() > MAX_CURVATURE


def test_bicycle_never_reverses_towards_a_point_behind():
    plan = np.tile(np.array([[[-5.0, 0.0]]]), (1, 80, 1))  # a target behind the car
    r = bicycle(plan, np.array([[0.0, 0.0, 0.0, 3.0]]), DT)
    assert np.all(np.diff(r.xy[0, :, 0]) >= -1e-12)
    assert np.all(r.speed >= 0.0)
    np.testing.assert_allclose(r.speed[0, -1], 0.0)
    np.testing.assert_allclose(r.accel[0, :4], -MAX_ACCEL)


def test_batched_rows_are_independent():
    plans = np.concatenate([_circle(), np.stack([30.0 * T, np.zeros_like(T)], -1)[None]])
    poses = np.array([[0.0, 0.0, 0.0, 10.0], [0.0, 0.0, 0.0, 10.0]])
    both = bicycle(plans, poses, DT)
    one = bicycle(plans[:1], poses[:1], DT)
    np.testing.assert_array_equal(both.xy[:1], one.xy)
    with pytest.raises(ValueError, match="pose0"):
        bicycle(plans, poses[:1], DT)
