"""Signed distance from points to road-edge polylines (positive off the road), with a grid index for many points."""
from __future__ import annotations

import numpy as np


TIE_EPS_M = 1e-7  # [m] segments this close to the nearest distance are treated as tied
_BRUTE_FORCE_PAIRS = 2_000_000  # point x segment pairs evaluated in one dense block
CELL_M = 4.0  # [m] side of the EdgeIndex grid cells


# ----------------------------------------------------------------------------- signed distance


def _segment_parts(segments: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-segment start x, y, direction x, y, safe squared length and length, each (S,)."""
    ax, ay = segments[:, 0, 0].copy(), segments[:, 0, 1].copy()
    dx, dy = segments[:, 1, 0] - ax, segments[:, 1, 1] - ay
    len2 = dx * dx + dy * dy
    safe = np.where(len2 > 0, len2, 1.0)  # a zero-length segment acts as a point
    return ax, ay, dx, dy, safe, np.sqrt(safe)


def _pair_terms(px, py, ax, ay, dx, dy, safe, norm) -> tuple[np.ndarray, np.ndarray]:
    """Distance from points to segments and the signed offset across each segment's line
    (positive on its LEFT), elementwise on broadcasting arrays: one formula for every path."""
    wx, wy = px - ax, py - ay
    u = np.clip((wx * dx + wy * dy) / safe, 0.0, 1.0)
    rx, ry = wx - u * dx, wy - u * dy
    return np.sqrt(rx * rx + ry * ry), (dx * wy - dy * wx) / norm


def _group_reduce(ufunc: np.ufunc, values: np.ndarray, counts: np.ndarray, empty: float) -> np.ndarray:
    """ufunc over consecutive groups of `values` with sizes `counts` (n,); `empty` for empty groups."""
    out = np.full(len(counts), empty)
    has = counts > 0
    if has.any():
        out[has] = ufunc.reduceat(values, (np.cumsum(counts) - counts)[has])
    return out


def _resolve(dist: np.ndarray, cross: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest distance and the side of the nearest segment per point, from point-major pair arrays."""
    owner = np.repeat(np.arange(len(counts)), counts)
    best = _group_reduce(np.minimum, dist, counts, np.inf)
    # Among segments tied for nearest (e.g. both sides of a shared vertex) the one the point lies
    # farthest from across its line decides the sign: the angle-weighted pseudo-normal test.
    score = np.where(dist <= best[owner] + TIE_EPS_M, np.abs(cross), -1.0)
    top = _group_reduce(np.maximum, score, counts, -1.0)
    side = _group_reduce(np.maximum, np.where(score == top[owner], cross, -np.inf), counts, -np.inf)
    return best, side


def _nearest_signed(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Dense core: (P, 2) points vs (S, 2, 2) segments -> (P,) signed distance."""
    parts = [v[None, :] for v in _segment_parts(segments)]  # each (1, S)
    dist, cross = _pair_terms(points[:, 0:1], points[:, 1:2], *parts)  # (P, S)
    best = dist.min(axis=1)  # (P,)
    score = np.where(dist <= best[:, None] + TIE_EPS_M, np.abs(cross), -1.0)  # (P, S)
    top = score.max(axis=1, keepdims=True)
    side = np.where(score == top, cross, -np.inf).max(axis=1)  # (P,)
    return np.where(side > 0, -best, best)


_LEVELS = (1, 2, 4, 8)  # half-widths [cells] of the search blocks tried before falling back to all segments


class EdgeIndex:
    """Road-edge segments (S, 2, 2) [m] bucketed in a uniform grid of `cell_m` [m] cells.

    `signed_distance(points)` finds each point's nearest segments in growing blocks of cells
    around it and gives exactly the answer of comparing against every segment.
    """

    def __init__(self, segments: np.ndarray, cell_m: float = CELL_M) -> None:
        segs = np.asarray(segments, np.float64).reshape(-1, 2, 2)
        if segs.shape[0] == 0:
            raise ValueError("signed_distance_to_edges: no road-edge segments")
        self.segments, self.cell_m = segs, float(cell_m)
        self._parts = _segment_parts(segs)
        # Cut segments into pieces no longer than a cell, so each piece's box spans at most 2 x 2 cells;
        # every cell a piece's box touches lists the whole segment.
        d = segs[:, 1] - segs[:, 0]  # (S, 2)
        pieces = np.maximum(1, np.ceil(np.linalg.norm(d, axis=1) / self.cell_m)).astype(np.int64)  # (S,)
        seg_id = np.repeat(np.arange(len(segs)), pieces)
        k = np.arange(len(seg_id)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        f0, f1 = k / pieces[seg_id], (k + 1) / pieces[seg_id]
        p0 = segs[seg_id, 0] + f0[:, None] * d[seg_id]  # (N, 2)
        p1 = segs[seg_id, 0] + f1[:, None] * d[seg_id]  # (N, 2)
        lo = self._cells(np.minimum(p0, p1))
        hi = self._cells(np.maximum(p0, p1))
        keys, ids = [], []
        for ox in (0, 1):
            for oy in (0, 1):
                ok = (lo[:, 0] + ox <= hi[:, 0]) & (lo[:, 1] + oy <= hi[:, 1])
                keys.append(self._key(lo[ok, 0] + ox, lo[ok, 1] + oy))
                ids.append(seg_id[ok])
        key, sid = np.concatenate(keys), np.concatenate(ids)
        order = np.lexsort((sid, key))  # by cell, then segment
        key, sid = key[order], sid[order]
        first = np.concatenate([[True], (key[1:] != key[:-1]) | (sid[1:] != sid[:-1])])  # drop repeats
        key, self._seg = key[first], sid[first]
        self._keys, self._starts, self._counts = np.unique(key, return_index=True, return_counts=True)

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        return np.clip(np.floor(xy / self.cell_m), -(2**30), 2**30).astype(np.int64)

    @staticmethod
    def _key(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
        return cx * (2**31) + cy

    def _candidates(self, cells: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-point segment counts (n,) and the flat segment ids, point-major, of each point's block."""
        off = np.arange(-m, m + 1)
        qx = (cells[:, 0:1, None] + off[None, :, None]).repeat(len(off), 2).reshape(len(cells), -1)  # (n, B)
        qy = (cells[:, 1:2, None] + off[None, None, :]).repeat(len(off), 1).reshape(len(cells), -1)  # (n, B)
        q = self._key(qx, qy)
        idx = np.minimum(np.searchsorted(self._keys, q), len(self._keys) - 1)
        found = self._keys[idx] == q
        counts = np.where(found, self._counts[idx], 0).reshape(-1)  # (n * B,)
        starts = np.where(found, self._starts[idx], 0).reshape(-1)
        total = int(counts.sum())
        pos = np.repeat(starts - (np.cumsum(counts) - counts), counts) + np.arange(total)
        return counts.reshape(len(cells), -1).sum(1), self._seg[pos]

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (...) [m] of points (..., 2); see signed_distance_to_edges."""
        pts = np.asarray(points, np.float64)
        flat = pts.reshape(-1, 2)  # (P, 2)
        out = np.full(len(flat), np.nan)  # a non-finite point has no distance
        todo = np.flatnonzero(np.isfinite(flat).all(axis=1))
        cells = self._cells(np.where(np.isfinite(flat), flat, 0.0))
        # Distance from each point to the edges of its own cell; a block m cells wide around it
        # reaches at least m cells plus this much in every direction.
        rel = flat - cells * self.cell_m
        inner = np.minimum(rel.min(axis=1), (self.cell_m - rel).min(axis=1))  # (P,)
        for m in _LEVELS:
            if not len(todo):
                break
            still = []
            for chunk in np.array_split(todo, max(1, len(todo) * (2 * m + 1) ** 2 * 8 // _BRUTE_FORCE_PAIRS)):
                per_point, seg = self._candidates(cells[chunk], m)
                px = np.repeat(flat[chunk, 0], per_point)  # (n,)
                py = np.repeat(flat[chunk, 1], per_point)  # (n,)
                dist, cross = _pair_terms(px, py, *(v[seg] for v in self._parts))  # (n,)
                best, side = _resolve(dist, cross, per_point)
                # Every segment outside the block is farther than this: nearer answers are final.
                done = best + TIE_EPS_M < m * self.cell_m + inner[chunk]
                out[chunk[done]] = np.where(side[done] > 0, -best[done], best[done])
                still.append(chunk[~done])
            todo = np.concatenate(still)
        step = max(1, _BRUTE_FORCE_PAIRS // len(self.segments))
        for s in range(0, len(todo), step):
            out[todo[s:s + step]] = _nearest_signed(flat[todo[s:s + step]], self.segments)
        return out.reshape(pts.shape[:-1])


def signed_distance_to_edges(points: np.ndarray, segments: np.ndarray | EdgeIndex) -> np.ndarray:
    """Signed distance (...) [m] from points (..., 2) to the nearest of (S, 2, 2) road-edge segments.

    Distance is to the segments themselves, not only their vertices. It is positive when the
    point lies on the RIGHT of the nearest segment's direction: WOMD road edges keep the road
    on their left, so positive means off-road. Pass an EdgeIndex to reuse one across calls.
    A non-finite point gets NaN. Raises ValueError when there are no segments.
    """
    if isinstance(segments, EdgeIndex):
        return segments.signed_distance(points)
    pts = np.asarray(points, np.float64)
    segs = np.asarray(segments, np.float64).reshape(-1, 2, 2)
    if segs.shape[0] == 0:
        raise ValueError("signed_distance_to_edges: no road-edge segments")
    flat = pts.reshape(-1, 2)
    if len(flat) * len(segs) <= _BRUTE_FORCE_PAIRS:
        return (_nearest_signed(flat, segs) if len(flat) else np.zeros(0)).reshape(pts.shape[:-1])
    return EdgeIndex(segs).signed_distance(pts)
