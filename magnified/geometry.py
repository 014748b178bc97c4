"""Planar geometry for planning metrics: oriented boxes, box overlap, plan headings, signed edge distance."""
from __future__ import annotations

import numpy as np

OVERLAP_EPS_M = 1e-6  # [m] boxes must interpenetrate deeper than this on every axis to overlap
STOP_STEP_M = 0.05  # [m per step] slower than this the plan is "stopped" and its heading is held
TIE_EPS_M = 1e-7  # [m] segments this close to the nearest distance are treated as tied
_BRUTE_FORCE_PAIRS = 2_000_000  # point x segment pairs evaluated in one dense block
_CELL_M = 8.0  # [m] side of the point cells used to prune far segments


# ----------------------------------------------------------------------------- boxes


def box_corners(x, y, heading, length, width) -> np.ndarray:
    """Corners of oriented boxes, counter-clockwise from front-left: (..., 4, 2) float64 [m].

    All inputs broadcast against each other; x, y [m] centre, heading [rad] from +x,
    length along the heading [m], width across it [m].
    """
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    # Body-frame signs of the corners: front-left, rear-left, rear-right, front-right (CCW).
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    dl = hl[..., None] * sl  # (..., 4)
    dw = hw[..., None] * sw  # (..., 4)
    cx = x[..., None] + dl * c[..., None] - dw * s[..., None]  # (..., 4)
    cy = y[..., None] + dl * s[..., None] + dw * c[..., None]  # (..., 4)
    return np.stack([cx, cy], axis=-1)  # (..., 4, 2)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)  # a degenerate edge gives a zero axis: it separates everything


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray, eps: float = OVERLAP_EPS_M) -> np.ndarray:
    """Whether rectangles a and b interpenetrate: (...) bool, from (..., 4, 2) corners that broadcast.

    Separating-axis test on the two edge directions of each rectangle. Boxes that only
    touch (overlap depth <= eps on some axis) do not overlap; a zero-area box overlaps nothing.
    """
    a = np.asarray(corners_a, np.float64)
    b = np.asarray(corners_b, np.float64)
    a, b = np.broadcast_arrays(a, b)
    axes = np.stack([a[..., 1, :] - a[..., 0, :], a[..., 2, :] - a[..., 1, :],
                     b[..., 1, :] - b[..., 0, :], b[..., 2, :] - b[..., 1, :]], axis=-2)  # (..., 4, 2)
    axes = _unit(axes)
    valid_axis = np.any(axes != 0, axis=-1)  # (..., 4)
    pa = np.einsum("...kd,...cd->...kc", axes, a)  # (..., 4 axes, 4 corners)
    pb = np.einsum("...kd,...cd->...kc", axes, b)  # (..., 4 axes, 4 corners)
    depth = np.minimum(pa.max(-1) - pb.min(-1), pb.max(-1) - pa.min(-1))  # (..., 4)
    return np.all((depth > eps) & valid_axis, axis=-1)


def box_circles(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding circles of (..., 4, 2) boxes: centres (..., 2) and radii (...) [m]."""
    centre = corners.mean(axis=-2)  # (..., 2)
    radius = np.linalg.norm(corners - centre[..., None, :], axis=-1).max(-1)  # (...)
    return centre, radius


# ----------------------------------------------------------------------------- headings


def plan_headings(xy: np.ndarray, initial_heading, origin_xy=None, stop_step_m: float = STOP_STEP_M) -> np.ndarray:
    """Headings (..., T) [rad] of a plan xy (..., T, 2) [m] from its tangent.

    The plan starts from `origin_xy` (..., 2) (default 0, the ego at t0 in its own frame) with
    heading `initial_heading` (...). The tangent at step t is the central difference
    p[t+1] - p[t-1] (backward at the last step, p[0] = origin). Where the plan moves less than
    `stop_step_m` per step the previous heading is held, so a stopped ego keeps its heading.
    """
    xy = np.asarray(xy, np.float64)
    t = xy.shape[-2]
    lead = xy.shape[:-2]
    h0 = np.broadcast_to(np.asarray(initial_heading, np.float64), lead)
    o = np.zeros(lead + (2,)) if origin_xy is None else np.broadcast_to(np.asarray(origin_xy, np.float64), lead + (2,))
    if t == 0:
        return np.zeros(lead + (0,))
    p = np.concatenate([o[..., None, :], xy], axis=-2)  # (..., T+1, 2)
    ahead = np.minimum(np.arange(1, t + 1) + 1, t)  # index into p of the point after step t
    behind = np.arange(0, t)  # index into p of the point before step t
    tangent = p[..., ahead, :] - p[..., behind, :]  # (..., T, 2)
    span = (ahead - behind).astype(np.float64)  # (T,) steps covered by each difference
    moving = np.linalg.norm(tangent, axis=-1) >= stop_step_m * span  # (..., T)
    raw = np.arctan2(tangent[..., 1], tangent[..., 0])  # (..., T)
    # Forward-fill: each step takes the heading of the last moving step at or before it.
    last = np.where(moving, np.arange(t), -1)
    last = np.maximum.accumulate(last, axis=-1)  # (..., T)
    filled = np.take_along_axis(raw, np.maximum(last, 0), axis=-1)
    return np.where(last >= 0, filled, h0[..., None])


# ----------------------------------------------------------------------------- signed distance


def _nearest_signed(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Dense core: (P, 2) points vs (S, 2, 2) segments -> (P,) signed distance."""
    a = segments[None, :, 0, :]  # (1, S, 2)
    d = segments[None, :, 1, :] - a  # (1, S, 2)
    w = points[:, None, :] - a  # (P, S, 2)
    len2 = (d * d).sum(-1)  # (1, S)
    u = np.clip((w * d).sum(-1) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)  # (P, S)
    r = w - u[..., None] * d  # (P, S, 2)
    dist = np.sqrt((r * r).sum(-1))  # (P, S)
    # Signed offset from the segment's line, positive on its LEFT (the road side).
    cross = (d[..., 0] * w[..., 1] - d[..., 1] * w[..., 0]) / np.sqrt(np.where(len2 > 0, len2, 1.0))  # (P, S)
    best = dist.min(axis=1)  # (P,)
    tied = dist <= best[:, None] + TIE_EPS_M  # (P, S)
    # Among tied segments (e.g. both sides of a shared vertex) the one the point lies farthest from,
    # measured across its line, decides the sign: equal to the angle-weighted pseudo-normal test.
    pick = np.where(tied, np.abs(cross), -1.0).argmax(axis=1)  # (P,)
    side = cross[np.arange(len(points)), pick]
    return np.where(side > 0, -best, best)


def _segment_boxes(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return segments.min(axis=1), segments.max(axis=1)  # (S, 2), (S, 2)


def signed_distance_to_edges(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Signed distance (...) [m] from points (..., 2) to the nearest of (S, 2, 2) road-edge segments.

    Distance is to the segments themselves, not only their vertices. It is positive when the
    point lies on the RIGHT of the nearest segment's direction: WOMD road edges keep the road
    on their left, so positive means off-road. Raises ValueError when there are no segments.
    """
    pts = np.asarray(points, np.float64)
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 2)
    if segs.shape[0] == 0:
        raise ValueError("signed_distance_to_edges: no road-edge segments")
    shape = pts.shape[:-1]
    flat = pts.reshape(-1, 2)  # (P, 2)
    out = np.empty(len(flat))
    if len(flat) * len(segs) <= _BRUTE_FORCE_PAIRS:
        out[:] = _nearest_signed(flat, segs) if len(flat) else out
        return out.reshape(shape)
    seg_lo, seg_hi = _segment_boxes(segs)
    cell = np.floor(flat / _CELL_M).astype(np.int64)  # (P, 2)
    _, inverse = np.unique(cell, axis=0, return_inverse=True)
    order = np.argsort(inverse.reshape(-1), kind="stable")
    bounds = np.flatnonzero(np.diff(inverse.reshape(-1)[order])) + 1
    for group in np.split(order, bounds):
        gp = flat[group]  # (G, 2)
        lo, hi = gp.min(0), gp.max(0)
        centre = 0.5 * (lo + hi)
        # The distance field is 1-Lipschitz, so no point of this cell is farther than this from an edge.
        upper = abs(_nearest_signed(centre[None], segs)[0]) + 0.5 * float(np.linalg.norm(hi - lo))
        gap = np.maximum(np.maximum(seg_lo - hi, lo - seg_hi), 0.0)  # (S, 2) box-to-box gap
        near = np.flatnonzero(np.hypot(gap[:, 0], gap[:, 1]) <= upper + 2 * TIE_EPS_M)
        for start in range(0, len(gp), max(1, _BRUTE_FORCE_PAIRS // max(len(near), 1))):
            stop = start + max(1, _BRUTE_FORCE_PAIRS // max(len(near), 1))
            out[group[start:stop]] = _nearest_signed(gp[start:stop], segs[near])
    return out.reshape(shape)
