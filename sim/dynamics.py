"""Ego dynamics: turn a 10 Hz plan into the ego's executed poses (waypoint follower or kinematic bicycle)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from magnified.metrics.geometry import plan_headings

MAX_ACCEL = 6.0  # [m/s^2] bicycle: |acceleration| clip
MAX_CURVATURE = 0.3  # [1/m] bicycle: |curvature| clip
_EPS = 1e-9


@dataclass(frozen=True)
class EgoRollout:
    """Executed ego motion for B plans over T steps of dt, in the plan's frame (world in the simulator).

    xy         (B, T, 2) float64 [m] centre positions at steps 1..T (step 0 is the start pose)
    heading    (B, T) float64 [rad]
    speed      (B, T) float64 [m/s], >= 0
    accel      (B, T) float64 [m/s^2], the acceleration applied during each step
    curvature  (B, T) float64 [1/m], the curvature driven during each step
    """

    xy: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    curvature: np.ndarray

    def validate(self) -> None:
        b, t = self.heading.shape
        for name in ("speed", "accel", "curvature"):
            if getattr(self, name).shape != (b, t):
                raise ValueError(f"EgoRollout.{name} must be {(b, t)}, got {getattr(self, name).shape}")
        if self.xy.shape != (b, t, 2):
            raise ValueError(f"EgoRollout.xy must be {(b, t, 2)}, got {self.xy.shape}")

    def pose(self, step: int) -> np.ndarray:
        """(B, 4) [x, y, heading, speed] after `step` + 1 steps."""
        return np.stack([self.xy[:, step, 0], self.xy[:, step, 1], self.heading[:, step], self.speed[:, step]], -1)


def _check_inputs(plan_xy: np.ndarray, pose0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    plan_xy = np.asarray(plan_xy, dtype=np.float64)
    pose0 = np.asarray(pose0, dtype=np.float64)
    if plan_xy.ndim != 3 or plan_xy.shape[-1] != 2:
        raise ValueError(f"plan_xy must be (B, T, 2), got {plan_xy.shape}")
    if pose0.shape != (plan_xy.shape[0], 4):
        raise ValueError(f"pose0 must be ({plan_xy.shape[0]}, 4) [x, y, heading, speed], got {pose0.shape}")
    return plan_xy, pose0


def waypoint(plan_xy: np.ndarray, pose0: np.ndarray, dt: float) -> EgoRollout:
    """Follow the plan exactly: positions are the plan, headings its tangent (magnified.metrics.geometry.plan_headings,
    the same rule the metrics use, held through stops), speeds its step lengths / dt."""
    plan_xy, pose0 = _check_inputs(plan_xy, pose0)
    heading = plan_headings(plan_xy, pose0[:, 2], origin_xy=pose0[:, :2])  # (B, T)
    prev = np.concatenate([pose0[:, None, :2], plan_xy[:, :-1]], axis=1)  # (B, T, 2)
    step = np.linalg.norm(plan_xy - prev, axis=-1)  # (B, T) [m]
    speed = step / dt  # (B, T)
    accel = np.diff(np.concatenate([pose0[:, 3:4], speed], axis=1), axis=1) / dt  # (B, T)
    dyaw = np.diff(np.concatenate([pose0[:, 2:3], heading], axis=1), axis=1)  # (B, T)
    dyaw = np.pi - np.mod(np.pi - dyaw, 2 * np.pi)
    curvature = np.where(step > 1e-3, dyaw / np.maximum(step, 1e-3), 0.0)  # (B, T)
    return EgoRollout(plan_xy.copy(), heading, speed, accel, curvature)


def _arc_to(target: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curvature and arc length of the circle tangent to (x, y, yaw) that passes through target (B, 2).

    A target at or behind the vehicle (it cannot reverse) asks for zero length and zero curvature.
    """
    dx, dy = target[:, 0] - x, target[:, 1] - y
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy  # target in the vehicle frame
    chord2 = lx * lx + ly * ly
    ahead = (lx > 0) & (chord2 > _EPS)
    kappa = np.where(ahead, 2.0 * ly / np.maximum(chord2, _EPS), 0.0)
    theta = 2.0 * np.arctan2(ly, lx)  # heading change along the arc
    arc = np.where(np.abs(kappa) > 1e-6, theta / np.where(np.abs(kappa) > 1e-6, kappa, 1.0), np.sqrt(chord2))
    return kappa, np.where(ahead, arc, 0.0)


def bicycle(plan_xy: np.ndarray, pose0: np.ndarray, dt: float,
            max_accel: float = MAX_ACCEL, max_curvature: float = MAX_CURVATURE) -> EgoRollout:
    """Track the plan with a kinematic bicycle model through its inverse.

    Each step, the inverse model gives the curvature and the speed that land exactly on the next plan
    point (a constant-curvature arc driven at the step's new speed); acceleration is clipped to
    +-max_accel and curvature to +-max_curvature, then the model is integrated exactly along the arc.
    A feasible plan is reproduced to rounding; an infeasible one is followed as closely as the clips
    allow, and the next step aims at the next plan point from wherever the vehicle actually is.
    """
    plan_xy, pose0 = _check_inputs(plan_xy, pose0)
    b, t = plan_xy.shape[:2]
    x, y, yaw, v = (pose0[:, i].copy() for i in range(4))
    out = {k: np.zeros((b, t)) for k in ("x", "y", "yaw", "v", "a", "k")}
    for i in range(t):
        kappa, arc = _arc_to(plan_xy[:, i], x, y, yaw)  # (B,), (B,)
        accel = np.clip((arc / dt - v) / dt, -max_accel, max_accel)  # (B,)
        kappa = np.clip(kappa, -max_curvature, max_curvature)
        v_new = np.maximum(v + accel * dt, 0.0)
        accel = (v_new - v) / dt  # what was applied once the speed floor is hit
        ds = v_new * dt
        yaw_new = yaw + kappa * ds
        turning = np.abs(kappa) > 1e-6
        safe_k = np.where(turning, kappa, 1.0)
        x = x + np.where(turning, (np.sin(yaw_new) - np.sin(yaw)) / safe_k, ds * np.cos(yaw))
        y = y + np.where(turning, (np.cos(yaw) - np.cos(yaw_new)) / safe_k, ds * np.sin(yaw))
        yaw, v = np.pi - np.mod(np.pi - yaw_new, 2 * np.pi), v_new
        for k, val in (("x", x), ("y", y), ("yaw", yaw), ("v", v), ("a", accel), ("k", kappa)):
            out[k][:, i] = val
    return EgoRollout(np.stack([out["x"], out["y"]], -1), out["yaw"], out["v"], out["a"], out["k"])


DynamicsFn = Callable[[np.ndarray, np.ndarray, float], EgoRollout]


def _registry(**entries: DynamicsFn) -> dict[str, DynamicsFn]:
    return dict(entries)


DYNAMICS: dict[str, DynamicsFn] = _registry(waypoint=waypoint, bicycle=bicycle)


def get_dynamics(name: str) -> DynamicsFn:
    if name not in DYNAMICS:
        raise ValueError(f"unknown ego dynamics {name!r} (known: {', '.join(DYNAMICS)})")
    return DYNAMICS[name]
