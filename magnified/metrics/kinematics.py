"""Kinematic feasibility of a plan, Waymax-style: |acceleration| and steering-curvature bounds per step."""
from __future__ import annotations

import numpy as np

from magnified.metrics.geometry import plan_headings
from magnified.metrics.masked import Masked
from magnified.types.frame import wrap_angle


MAX_ACCEL = 10.4  # [m/s^2] Waymax kinematic-infeasibility bound on |acceleration|
MAX_CURVATURE = 0.3  # [1/m] Waymax bound on |steering curvature|
MIN_STEP_M = 0.05  # [m per step] curvature is only judged where the plan moves at least this much


# ----------------------------------------------------------------------------- kinematics


def kinematic_flags(plan: np.ndarray, dt: float = 0.1, initial_speed=None, initial_heading=0.0,
                    origin_xy=None, plan_valid: np.ndarray | None = None, window_steps: int = 1) -> Masked:
    """Per-step Waymax-style infeasibility (B, T) bool: |accel| > 10.4 m/s^2 or |curvature| > 0.3 1/m.

    Speeds are finite differences of the plan (from `origin_xy`, default 0) over dt [s];
    step 1's acceleration needs `initial_speed` (B,) [m/s] and is not judged without it.
    Curvature is the heading change over the distance travelled, judged only where the plan
    moves faster than 0.5 m/s. Headings come from `plan_headings`.

    `window_steps` w > 1 judges the plan at every w-th step (dt * w apart) and flags all w
    steps of a bad window: use the written rate for plans upsampled linearly from it (e.g. 5 for
    2 Hz plans at 10 Hz), whose accelerations are otherwise concentrated into single steps.
    Steps where `plan_valid` (B, T) is False, or follow an invalid step, are never flagged.
    """
    plan = np.asarray(plan, np.float64)
    b, t = plan.shape[:2]
    w = int(window_steps)
    pv = np.ones((b, t), bool) if plan_valid is None else np.asarray(plan_valid, bool)
    o = np.zeros((b, 2)) if origin_xy is None else np.broadcast_to(np.asarray(origin_xy, np.float64), (b, 2))
    n = t // w
    knots = plan[:, w - 1:n * w:w]  # (B, n, 2) the judged steps
    ok = pv[:, :n * w].reshape(b, n, w).all(-1)  # (B, n) the whole window is valid
    ok = ok & np.concatenate([np.ones((b, 1), bool), ok[:, :-1]], axis=1)
    h = dt * w  # [s] between judged steps
    p = np.concatenate([o[:, None], knots], axis=1)  # (B, n+1, 2)
    step = np.linalg.norm(np.diff(p, axis=1), axis=-1)  # (B, n) [m]
    speed = step / h  # (B, n) [m/s]
    h0 = np.broadcast_to(np.asarray(initial_heading, np.float64), (b,))
    if initial_speed is None:
        prev = np.concatenate([speed[:, :1], speed[:, :-1]], axis=1)
        accel_ok = np.arange(n)[None] >= 1
    else:
        prev = np.concatenate([np.broadcast_to(np.asarray(initial_speed, np.float64), (b,))[:, None], speed[:, :-1]], 1)
        accel_ok = np.ones((1, n), bool)
    accel = (speed - prev) / h  # (B, n) [m/s^2]
    heading = plan_headings(knots, h0, origin_xy=o, stop_step_m=MIN_STEP_M * w)  # (B, n)
    h_prev = np.concatenate([h0[:, None], heading[:, :-1]], axis=1)
    moving = step >= MIN_STEP_M * w
    curvature = np.abs(wrap_angle(heading - h_prev)) / np.maximum(step, MIN_STEP_M * w)  # (B, n) [1/m]
    bad = ok & ((accel_ok & (np.abs(accel) > MAX_ACCEL)) | (moving & (curvature > MAX_CURVATURE)))
    flags = np.zeros((b, t), bool)
    flags[:, :n * w] = np.repeat(bad, w, axis=1)
    return Masked(flags, pv.copy())


def kinematic_infeasibility(plan: np.ndarray, dt: float = 0.1, initial_speed=None, initial_heading=0.0,
                            origin_xy=None, plan_valid: np.ndarray | None = None, window_steps: int = 1) -> Masked:
    """Whether any step of each plan (B, T, 2) is kinematically infeasible (see kinematic_flags):
    (B,) bool, valid where the plan has at least two judged valid steps."""
    flags, ok = kinematic_flags(plan, dt, initial_speed, initial_heading, origin_xy, plan_valid, window_steps)
    judged = ok[:, :(ok.shape[1] // window_steps) * window_steps].sum(axis=1) // window_steps
    return Masked(flags.any(axis=1), judged >= 2)
