"""Planar geometry for planning metrics: oriented boxes, box overlap and plan headings."""
from __future__ import annotations

import numpy as np


OVERLAP_EPS_M = 1e-6  # [m] boxes must interpenetrate deeper than this on every axis to overlap
STOP_STEP_M = 0.05  # [m per step] slower than this the plan is "stopped" and its heading is held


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


def frame_rows(corners: np.ndarray) -> np.ndarray:
    """box_frames of rectangles (N, 4, 2) or (N, 8) as rows (6, N) float64: one contiguous row per field."""
    g = np.asarray(corners, np.float64).reshape(-1, 8).T  # (8, N): x0 y0 x1 y1 x2 y2 x3 y3 as rows
    out = np.empty((6, g.shape[1]))
    np.add(g[0], g[4], out=out[0])
    np.add(g[1], g[5], out=out[1])
    out[:2] *= 0.5  # centre: the midpoint of the front-left / rear-right diagonal
    lx, ly = np.subtract(g[0], g[2], out=out[2]), np.subtract(g[1], g[3], out=out[3])  # front-left - rear-left
    wx, wy = g[2] - g[4], g[3] - g[5]  # rear-left minus rear-right
    length = lx * lx
    length += ly * ly
    np.sqrt(length, out=length)
    width = wx * wx
    width += wy * wy
    np.sqrt(width, out=width)
    if len(length) and length.min() > 0 and width.min() > 0:  # the usual case: every box has an area
        out[2:4] /= length  # unit length axis
        np.multiply(length, 0.5, out=out[4])
        np.multiply(width, 0.5, out=out[5])
        return out
    ok = (length > 0) & (width > 0)
    out[2:4] *= np.where(ok, 1.0 / np.where(ok, length, 1.0), 0.0)
    np.multiply(0.5 * length, ok, out=out[4])
    np.multiply(0.5 * width, ok, out=out[5])
    return out


def box_frames(corners: np.ndarray) -> np.ndarray:
    """Rectangles (..., 4, 2) in box_corners order as frames (..., 6): centre x, y [m], unit
    length axis x, y, half length, half width [m]. A zero-area box has half extents 0."""
    c = np.asarray(corners, np.float64)
    return frame_rows(c).T.reshape(c.shape[:-2] + (6,))


def _depths_exceed(a, b, eps: float) -> np.ndarray:
    """The separating-axis test on two frames given as 6 broadcasting arrays each (box_frames fields):
    whether the overlap depth on each of the four axes (each box's length and width direction) exceeds eps."""
    return _min_depth(a, b) > eps


def _min_depth(a, b) -> np.ndarray:
    """The smallest overlap depth [m] of two frames (6 broadcasting arrays each) over the four separating axes:
    positive when they interpenetrate, minus their separation along the best separating axis otherwise."""
    ax, ay, aux, auy, al, aw = a
    bx, by, bux, buy, bl, bw = b
    dx, dy = bx - ax, by - ay
    c = np.abs(aux * bux + auy * buy)  # |cos| of the angle between the boxes
    s = np.abs(aux * buy - auy * bux)  # |sin|
    depth = al + bl * c + bw * s - np.abs(dx * aux + dy * auy)
    depth = np.minimum(depth, aw + bl * s + bw * c - np.abs(aux * dy - auy * dx))
    depth = np.minimum(depth, bl + al * c + aw * s - np.abs(dx * bux + dy * buy))
    return np.minimum(depth, bw + al * s + aw * c - np.abs(bux * dy - buy * dx))


def box_gaps(ego_corners: np.ndarray, agent_corners: np.ndarray, agent_valid: np.ndarray) -> np.ndarray:
    """The ego's clearance to the nearest other box at each step: (K, T) float64 [m], from ego corners (K, T, 4, 2)
    and the agents' (A, T, 4, 2) with valid (A, T). The clearance is the boxes' separation along their best
    separating axis (the distance itself when the nearest features face each other, never more than it), negative
    by the overlap depth when they interpenetrate, +inf with no valid agent with an area at that step."""
    fe = box_frames(ego_corners)[:, :, None]  # (K, T, 1, 6)
    fa = np.swapaxes(box_frames(agent_corners), 0, 1)[None]  # (1, T, A, 6)
    if fa.shape[2] == 0:
        return np.full(fe.shape[:2], np.inf)
    with np.errstate(invalid="ignore"):
        gap = -_min_depth([fe[..., i] for i in range(6)], [fa[..., i] for i in range(6)])  # (K, T, A)
    usable = np.swapaxes(np.asarray(agent_valid, bool), 0, 1)[None] & (fa[..., 4] > 0) & ~np.isnan(gap)
    return np.where(usable, gap, np.inf).min(-1)


def frames_overlap(fa: np.ndarray, fb: np.ndarray, eps: float = OVERLAP_EPS_M) -> np.ndarray:
    """boxes_overlap on box_frames (..., 6) that broadcast: (...) bool."""
    a, b = [fa[..., i] for i in range(6)], [fb[..., i] for i in range(6)]
    return _depths_exceed(a, b, eps) & (a[4] > 0) & (b[4] > 0)


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray, eps: float = OVERLAP_EPS_M) -> np.ndarray:
    """Whether rectangles a and b interpenetrate: (...) bool, from (..., 4, 2) corners that broadcast
    (box_corners order: front-left, rear-left, rear-right, front-right).

    Separating-axis test on the two edge directions of each rectangle. Boxes that only
    touch (overlap depth <= eps on some axis) do not overlap; a zero-area box overlaps nothing.
    """
    return frames_overlap(box_frames(corners_a), box_frames(corners_b), eps)


def box_circles(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding circles of (..., 4, 2) rectangles: centres (..., 2) and radii (...) [m]."""
    c = np.asarray(corners, np.float64)
    centre = 0.5 * (c[..., 0, :] + c[..., 2, :])  # (..., 2) diagonal midpoint
    diag = c[..., 0, :] - c[..., 2, :]
    return centre, 0.5 * np.hypot(diag[..., 0], diag[..., 1])


# ----------------------------------------------------------------------------- many-box overlap

_CELLS_PER_REACH = 4  # [cells] x cells across the broad phase's widest half window
_MAX_CELLS_PER_BOX = 4  # [cells] the x grid holds at most this many cells per box (bounds its memory)
# Candidate pairs handled per block. Small blocks keep the scratch arrays at ~64 kB, reused from the heap:
# a few MB of temporaries per call would be handed back to the OS and page-faulted in again every call.
_CANDIDATE_CHUNK = 8192


def _extents(f: np.ndarray, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned half extents x, y (N,) [m] of frames (6, N), widened by `pad` [m]."""
    ux, uy = np.abs(f[2]), np.abs(f[3])
    return ux * f[4] + uy * f[5] + pad, uy * f[4] + ux * f[5] + pad


def _x_runs(ax: np.ndarray, reach: np.ndarray, ga: np.ndarray, bx: np.ndarray, gb: np.ndarray):
    """The broad phase's x sweep: b's sorted by (group, x cell) with a counting sort, and for each a
    the run [lo, lo + count) of sorted b's in its group whose cell lies within `reach` (N,) [m] of ax.
    Returns the sort order (M,), lo (N,) and count (N,)."""
    n = len(ax)
    g0, g1 = min(int(ga.min()), int(gb.min())), max(int(ga.max()), int(gb.max()))
    budget = _MAX_CELLS_PER_BOX * (n + len(bx))
    if g1 - g0 + 1 > budget:  # sparse group ids: renumber them densely
        _, inv = np.unique(np.concatenate([ga, gb]), return_inverse=True)
        ga, gb, g0, g1 = inv[:n], inv[n:], 0, int(inv.max())
    groups = g1 - g0 + 1
    x0 = min(float(bx.min()), float((ax - reach).min()))
    x1 = max(float(bx.max()), float((ax + reach).max()))
    cells = max(1, int(min((x1 - x0) * _CELLS_PER_REACH / max(float(reach.max()), 1e-12), budget // groups)))
    scale = cells / max(x1 - x0, 1e-12)  # [cells per m]

    def cell(x: np.ndarray) -> np.ndarray:  # monotone in x, so an x window is a run of cells
        return np.minimum(((x - x0) * scale).astype(np.int64), cells - 1)

    key = (gb - g0) * cells + cell(bx)  # (M,) cell of each b
    small = groups * cells < 2**16
    order = np.argsort(key.astype(np.uint16) if small else key, kind="stable" if small else None)  # radix if small
    start = np.zeros(groups * cells + 1, np.int64)
    np.cumsum(np.bincount(key, minlength=groups * cells), out=start[1:])  # (G*C+1,) first sorted b of each cell
    row = (ga - g0) * cells
    lo = start[row + cell(ax - reach)]
    return order, lo, start[row + cell(ax + reach) + 1] - lo


def _y_bounds(y: np.ndarray, hy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper y (N,) float32 of boxes with centres y (N,) and half extents hy (N,) [m]."""
    return (y - hy).astype(np.float32), (y + hy).astype(np.float32)


def overlapping_pairs(fa: np.ndarray, ga: np.ndarray, fb: np.ndarray, gb: np.ndarray,
                      eps: float = OVERLAP_EPS_M) -> tuple[np.ndarray, np.ndarray]:
    """All pairs (i, j) of boxes a and b in the same group (ga[i] == gb[j]) that overlap (boxes_overlap),
    as index arrays (n,) in order of i.

    fa (6, N) and fb (6, M) are finite frames as rows (frame_rows); ga (N,), gb (M,) ints. Broad
    phase: an x sweep (_x_runs) gives each a the b's its axis-aligned box can reach in x, of which
    it keeps those whose y extents meet its own (in float32, widened past any rounding). The
    separating-axis test decides the rest, a block of about _CANDIDATE_CHUNK candidates at a time.
    """
    empty = np.zeros(0, np.int64), np.zeros(0, np.int64)
    ga, gb = np.asarray(ga, np.int64), np.asarray(gb, np.int64)
    if not ((fa[4] > 0).all() and (fb[4] > 0).all()):  # a zero-area box overlaps nothing: drop them
        ka, kb = np.flatnonzero(fa[4] > 0), np.flatnonzero(fb[4] > 0)
        ia, ib = overlapping_pairs(fa[:, ka], ga[ka], fb[:, kb], gb[kb], eps)
        return ka[ia], kb[ib]
    n = fa.shape[1]
    if n == 0 or fb.shape[1] == 0:
        return empty
    # [m] widening of every extent: far above float64 rounding and float32 conversion (2^-24 relative).
    pad = 2.0**-20 * (1.0 + max(float(np.abs(fa[:2]).max()), float(np.abs(fb[:2]).max()))
                      + float((fa[4] + fa[5]).max()) + float((fb[4] + fb[5]).max()))
    hxa, hya = _extents(fa, pad)
    hxb, hyb = _extents(fb, pad)
    order, lo, counts = _x_runs(fa[0], hxa + float(hxb.max()), ga, fb[0], gb)
    ya_lo, ya_hi = _y_bounds(fa[1], hya)  # (N,)
    yb_lo, yb_hi = _y_bounds(fb[1][order], hyb[order])  # (M,) in sorted order
    ends = np.cumsum(counts)  # (N,) candidate pairs up to and including each a
    steps = np.arange(max(n, _CANDIDATE_CHUNK))  # reused slices of 0, 1, 2, ...
    cut = np.searchsorted(ends, np.arange(_CANDIDATE_CHUNK, int(ends[-1]), _CANDIDATE_CHUNK), "right")
    out_a, out_b = [], []
    for q0, q1 in zip([0, *cut], [*cut, n]):  # blocks of a's with about _CANDIDATE_CHUNK candidates
        if q0 == q1:
            continue
        c = counts[q0:q1]
        base = int(ends[q0 - 1]) if q0 else 0
        size = int(ends[q1 - 1]) - base  # candidates in this block
        pos = np.repeat(lo[q0:q1] - (ends[q0:q1] - c - base), c)  # (k,) into sorted b, less the pair's rank
        pos += steps[:size] if size <= len(steps) else np.arange(size)
        meet = np.repeat(ya_lo[q0:q1], c) < yb_hi[pos]  # (k,) the y extents meet
        meet &= yb_lo[pos] < np.repeat(ya_hi[q0:q1], c)
        near = np.flatnonzero(meet)
        ia, ib = np.repeat(steps[q0:q1], c)[near], order[pos[near]]
        hit = _depths_exceed(np.take(fa, ia, axis=1), np.take(fb, ib, axis=1), eps)
        out_a.append(ia[hit])
        out_b.append(ib[hit])
    return (np.concatenate(out_a), np.concatenate(out_b)) if out_a else empty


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
