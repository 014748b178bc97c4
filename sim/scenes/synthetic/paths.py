"""Polyline paths for synthetic maps: densified polylines, arcs, and arc-length-parameterised Paths."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def densify(xy: np.ndarray, step: float) -> np.ndarray:
    """Polyline (N, 2) with every segment split into pieces <= step [m]; all input vertices are kept."""
    xy = np.asarray(xy, np.float64)
    d = np.diff(xy, axis=0)  # (N-1, 2)
    keep = np.hypot(d[:, 0], d[:, 1]) > 1e-9
    xy = np.concatenate([xy[:1], xy[1:][keep]])
    d = np.diff(xy, axis=0)
    if not len(d):
        return xy
    n = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / step - 1e-9)).astype(np.int64)  # (N-1,)
    seg = np.repeat(np.arange(len(d)), n)
    frac = (np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)) / n[seg]
    return np.concatenate([xy[seg] + frac[:, None] * d[seg], xy[-1:]])


def arc(centre, radius: float, a0: float, a1: float, step: float = 0.5) -> np.ndarray:
    """Points (N, 2) of a circular arc from angle a0 to a1 [rad] (either sense), chord <= step [m]."""
    n = max(2, int(np.ceil(abs(a1 - a0) * radius / step)) + 1)
    a = np.linspace(a0, a1, n)
    return np.asarray(centre, np.float64) + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


# ----------------------------------------------------------------------------- paths


@dataclass(frozen=True)
class Path:
    """A polyline an agent follows.

    xy (K, 2) float64 [m]; s (K,) arclength [m]; heading (K,) [rad], unwrapped, averaged at vertices;
    curvature (K,) [1/m]; station (K,) reference-line station [m] of each vertex (road paths) or empty.
    """

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    station: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @staticmethod
    def from_xy(xy: np.ndarray, station: np.ndarray | None = None) -> "Path":
        xy = np.asarray(xy, np.float64)
        step = np.hypot(*np.diff(xy, axis=0).T)
        keep = np.concatenate([[True], step > 1e-6])
        xy = xy[keep]
        station = np.zeros(0) if station is None else np.asarray(station, np.float64)[keep]
        d = np.diff(xy, axis=0)  # (K-1, 2)
        ds = np.hypot(d[:, 0], d[:, 1])
        s = np.concatenate([[0.0], np.cumsum(ds)])
        seg_h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))  # (K-1,)
        heading = np.concatenate([seg_h[:1], 0.5 * (seg_h[1:] + seg_h[:-1]), seg_h[-1:]])
        if len(seg_h) > 1:
            k_mid = np.diff(seg_h) / (0.5 * (ds[1:] + ds[:-1]))  # (K-2,) at interior vertices
            curvature = np.concatenate([k_mid[:1], k_mid, k_mid[-1:]])
        else:
            curvature = np.zeros(len(xy))
        return Path(xy, s, heading, curvature, station)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) [m] and headings (...) [rad] at arclengths s (clipped to the path)."""
        s = np.clip(s, 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=-1)
        return xy, np.interp(s, self.s, self.heading)

    def s_at_station(self, u: float) -> float:
        """Arclength [m] where this road path passes reference station u [m]."""
        st = self.station
        if st[0] > st[-1]:
            return float(np.interp(-u, -st, self.s))
        return float(np.interp(u, st, self.s))

    def project(self, pts: np.ndarray, stride: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Arclength (N,) [m] of each point's foot on the path and its signed offset (N,) [m], left +.

        Exact for the nearest segment within `stride` vertices of the nearest every-`stride`-th vertex.
        """
        k = len(self.xy)
        px, py = pts[:, 0], pts[:, 1]
        cx, cy = self.xy[::stride, 0], self.xy[::stride, 1]
        d2 = (px[:, None] - cx[None]) ** 2 + (py[:, None] - cy[None]) ** 2  # (N, Kc)
        k0 = d2.argmin(1) * stride  # (N,)
        seg = np.clip(k0[:, None] + np.arange(-stride, stride)[None], 0, k - 2)  # (N, 2*stride) segment starts
        ax, ay = self.xy[seg, 0], self.xy[seg, 1]
        abx, aby = self.xy[seg + 1, 0] - ax, self.xy[seg + 1, 1] - ay
        apx, apy = px[:, None] - ax, py[:, None] - ay
        t = np.clip((apx * abx + apy * aby) / np.maximum(abx * abx + aby * aby, 1e-12), 0.0, 1.0)  # (N, C)
        rx, ry = apx - t * abx, apy - t * aby
        j = (rx * rx + ry * ry).argmin(1)  # (N,)
        rows = np.arange(len(pts))
        sg, tt = seg[rows, j], t[rows, j]
        s = self.s[sg] + tt * (self.s[sg + 1] - self.s[sg])
        cross = abx[rows, j] * apy[rows, j] - aby[rows, j] * apx[rows, j]
        return s, np.where(cross >= 0, 1.0, -1.0) * np.hypot(rx[rows, j], ry[rows, j])


def concat_paths(parts: list[np.ndarray]) -> tuple[Path, list[float]]:
    """One Path through consecutive polylines, and the arclength where each part starts (plus the end)."""
    xy = np.concatenate([parts[0]] + [p[1:] if np.allclose(p[0], parts[i][-1]) else p
                                      for i, p in enumerate(parts[1:])])
    path = Path.from_xy(xy)
    starts, acc = [0.0], 0.0
    for p in parts:
        acc += float(np.hypot(*np.diff(p, axis=0).T).sum())
        starts.append(acc)
    return path, starts
