"""Sim agents: log replay, and IDM car-following along each agent's logged path (Waymax-like)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import shapely

from magnified.types.scene import Scene

IDM_MIN_GAP = 2.0  # s0 [m]
IDM_TIME_HEADWAY = 2.0  # T [s]
IDM_MAX_ACCEL = 2.0  # a [m/s^2]
IDM_COMFORT_DECEL = 4.0  # b [m/s^2]
IDM_DELTA = 4.0  # acceleration exponent
MAX_DECEL = 10.0  # [m/s^2] hard braking limit of the IDM output
STATIC_SPEED = 1.0  # [m/s] agents whose logged speed never reaches this stay where they are
LEAD_LATERAL_M = 1.75  # [m] an object this close to an agent's path (half a 3.5 m lane) can lead it
PATH_EXTENSION_M = 200.0  # [m] each path continues straight past its last logged point
PATH_TOLERANCE_M = 0.02  # [m] logged paths are simplified to within this of the logged points
_DEDUP_M = 1e-3  # [m] consecutive logged points closer than this are one path vertex


@dataclass(frozen=True)
class AgentState:
    """Where the other agents are at the next step: (A,) arrays, world frame.

    x, y [m]; heading [rad]; vx, vy [m/s]; valid bool. Rows an agent model does not move are left to
    the caller (the simulator overwrites the ego's row).
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class IDMState:
    """IDM internal state for A agents along their logged paths, world frame.

    path_xy      (A, P, 2) float64 [m] polyline vertices, padded by repeating the last one
    path_s       (A, P) float64 [m] arc length at each vertex (non-decreasing)
    s            (A,) float64 [m] arc length of each agent along its path
    v            (A,) float64 [m/s] speed along the path, >= 0
    desired_v    (A,) float64 [m/s] free-road speed (the agent's maximum logged speed)
    controlled   (A,) bool: IDM moves it; static: held at its pose at the start; else log replay
    static       (A,) bool
    """

    path_xy: np.ndarray
    path_s: np.ndarray
    s: np.ndarray
    v: np.ndarray
    desired_v: np.ndarray
    controlled: np.ndarray
    static: np.ndarray


# ----------------------------------------------------------------------------- paths


def _agent_path(xy: np.ndarray, valid: np.ndarray, heading: float, t0: int) -> tuple[np.ndarray, float]:
    """One agent's logged path, simplified (Douglas-Peucker, PATH_TOLERANCE_M) and extended straight past
    its end, and the arc length along it of the agent's position at t0."""
    pts = xy[np.flatnonzero(valid)]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > _DEDUP_M])
    pts = pts[keep]
    if len(pts) >= 3:
        pts = np.asarray(shapely.LineString(pts).simplify(PATH_TOLERANCE_M, preserve_topology=False).coords)[:, :2]
    if len(pts) >= 2:
        direction = pts[-1] - pts[-2]
    else:
        direction = np.array([np.cos(heading), np.sin(heading)])
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    pts = np.concatenate([pts, pts[-1:] + PATH_EXTENSION_M * direction])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s_t0, _, _ = _project(pts[None], s[None], xy[t0][None])  # (1, 1)
    return pts, float(s_t0[0, 0])


def _interp_path(path_xy: np.ndarray, path_s: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (A, 2) and unit tangents (A, 2) at arc lengths s (A,) along padded paths (A, P, 2)."""
    p = path_s.shape[1]
    seg = np.clip((path_s <= s[:, None]).sum(axis=1) - 1, 0, p - 2)  # (A,)
    # Padding repeats the last vertex; step back to the last segment with length.
    seg_len = np.diff(path_s, axis=1)  # (A, P-1)
    last_real = (p - 2) - np.argmax(seg_len[:, ::-1] > 0, axis=1)  # (A,)
    seg = np.minimum(seg, last_real)
    rows = np.arange(len(s))
    a, b = path_xy[rows, seg], path_xy[rows, seg + 1]  # (A, 2)
    length = np.maximum(seg_len[rows, seg], 1e-9)
    tangent = (b - a) / length[:, None]
    pos = a + tangent * (s - path_s[rows, seg])[:, None]
    return pos, tangent


def _project(path_xy: np.ndarray, path_s: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project points (O, 2) onto every path (A, P, 2): arc length (A, O), lateral distance (A, O) [m]
    and the path tangent there (A, O, 2)."""
    a = path_xy[:, :-1]  # (A, S, 2)
    d = path_xy[:, 1:] - a  # (A, S, 2)
    len2 = np.maximum((d * d).sum(-1), 1e-12)  # (A, S)
    rel = pts[None, :, None, :] - a[:, None]  # (A, O, S, 2)
    dot = np.einsum("aosk,ask->aos", rel, d)  # (A, O, S)
    u = np.clip(dot / len2[:, None], 0.0, 1.0)  # (A, O, S)
    # |rel - u d|^2 without building the closest points
    dist2 = np.maximum(np.einsum("aosk,aosk->aos", rel, rel) - 2 * u * dot + u * u * len2[:, None], 0.0)  # (A, O, S)
    dist2 = np.where(len2[:, None] > 1e-10, dist2, np.inf)  # padding segments never match
    best = dist2.argmin(axis=-1)  # (A, O)
    ai = np.arange(path_xy.shape[0])[:, None]
    s = path_s[ai, best] + np.take_along_axis(u, best[..., None], -1)[..., 0] * np.sqrt(len2[ai, best])
    lateral = np.sqrt(np.take_along_axis(dist2, best[..., None], -1)[..., 0])
    tangent = d[ai, best] / np.sqrt(len2[ai, best])[..., None]
    return s, lateral, tangent


# ----------------------------------------------------------------------------- IDM


def idm_init(log: Scene) -> IDMState:
    """IDM state at the log's current time: every non-SDC agent valid then and moving at some point."""
    tr, t0 = log.tracks, log.current_time_index
    n = tr.num_objects
    speed = np.where(tr.valid, tr.speed, 0.0)
    desired = speed.max(axis=1).astype(np.float64)  # (A,)
    live = tr.valid[:, t0].copy()
    live[log.sdc_index] = False
    static = live & (desired < STATIC_SPEED)
    controlled = live & ~static
    paths, starts = [], np.zeros(n)
    for i in range(n):
        if controlled[i]:
            pts, starts[i] = _agent_path(tr.xy[i], tr.valid[i], float(tr.heading[i, t0]), t0)
        else:
            pts = np.zeros((2, 2))
        paths.append(pts)
    p = max(len(q) for q in paths) if paths else 2
    path_xy = np.stack([np.concatenate([q, np.repeat(q[-1:], p - len(q), 0)]) for q in paths]) if n else np.zeros((0, 2, 2))
    path_s = np.concatenate([np.zeros((n, 1)), np.cumsum(np.linalg.norm(np.diff(path_xy, axis=1), axis=-1), 1)], 1)
    v0 = np.where(controlled, speed[:, t0], 0.0).astype(np.float64)
    return IDMState(path_xy, path_s, starts, v0, desired, controlled, static)


def idm_accel(v: np.ndarray, desired_v: np.ndarray, gap: np.ndarray, lead_v: np.ndarray) -> np.ndarray:
    """IDM acceleration (A,) [m/s^2]; gap = inf where there is no lead. Clipped to [-MAX_DECEL, a]."""
    free = 1.0 - (v / np.maximum(desired_v, 1e-3)) ** IDM_DELTA
    dv = v - lead_v
    s_star = IDM_MIN_GAP + np.maximum(0.0, v * IDM_TIME_HEADWAY + v * dv / (2 * np.sqrt(IDM_MAX_ACCEL * IDM_COMFORT_DECEL)))
    interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 1e-3)) ** 2, 0.0)
    return np.clip(IDM_MAX_ACCEL * (free - interaction), -MAX_DECEL, IDM_MAX_ACCEL)


def idm_lead(state: IDMState, obj_xy: np.ndarray, obj_vel: np.ndarray, obj_length: np.ndarray,
             obj_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bumper-to-bumper gap (A,) [m] to each controlled agent's lead along its path, and the lead's speed
    along the path (A,) [m/s]; inf / 0 where none. Objects (O = A, the ego row included) are candidates
    when valid, ahead along the path and within LEAD_LATERAL_M of it."""
    n = len(obj_xy)
    gap, lead_v = np.full(n, np.inf), np.zeros(n)
    rows = np.flatnonzero(state.controlled)
    if len(rows) == 0:
        return gap, lead_v
    s_obj, lateral, tangent = _project(state.path_xy[rows], state.path_s[rows], obj_xy)  # (C, O)
    own = state.s[rows][:, None]
    cand = obj_valid[None, :] & (lateral < LEAD_LATERAL_M) & (s_obj > own)
    cand[np.arange(len(rows)), rows] = False  # an agent never leads itself
    g = s_obj - own - 0.5 * (obj_length[rows][:, None] + obj_length[None, :])  # (C, O)
    g = np.where(cand, g, np.inf)
    j = g.argmin(axis=1)  # (C,)
    ci = np.arange(len(rows))
    gap[rows] = g[ci, j]
    along = (obj_vel[j] * tangent[ci, j]).sum(-1)  # (C,)
    lead_v[rows] = np.where(np.isfinite(gap[rows]), np.maximum(along, 0.0), 0.0)
    return gap, lead_v


def idm_step(state: IDMState, obj_xy: np.ndarray, obj_vel: np.ndarray, obj_length: np.ndarray,
             obj_valid: np.ndarray, dt: float) -> tuple[IDMState, np.ndarray, np.ndarray, np.ndarray]:
    """Advance every controlled agent one step. Returns the new state, positions (A, 2), headings (A,)
    and velocities (A, 2) of controlled agents (other rows: zeros).

    An agent never advances past its lead's rear bumper, so it cannot pass through it.
    """
    gap, lead_v = idm_lead(state, obj_xy, obj_vel, obj_length, obj_valid)
    acc = idm_accel(state.v, state.desired_v, gap, lead_v)
    v_new = np.maximum(state.v + acc * dt, 0.0)
    ds = np.minimum(0.5 * (state.v + v_new) * dt, np.maximum(np.nan_to_num(gap, posinf=np.inf), 0.0))
    ds = np.where(state.controlled, ds, 0.0)
    v_new = np.where(state.controlled, v_new, 0.0)
    s_new = state.s + ds
    pos, tangent = _interp_path(state.path_xy, state.path_s, s_new)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    new = dataclasses.replace(state, s=s_new, v=v_new)
    return new, pos, heading, tangent * v_new[:, None]


def log_replay(log: Scene, t: int) -> AgentState:
    """Every agent's logged state at step t (invalid past the end of the log)."""
    tr = log.tracks
    if t >= tr.num_steps:
        z = np.zeros(tr.num_objects)
        return AgentState(z, z, z, z, z, np.zeros(tr.num_objects, bool))
    return AgentState(tr.x[:, t].copy(), tr.y[:, t].copy(), tr.heading[:, t].astype(np.float64),
                      tr.vx[:, t].astype(np.float64), tr.vy[:, t].astype(np.float64), tr.valid[:, t].copy())


AGENT_MODELS = ("log", "idm")
