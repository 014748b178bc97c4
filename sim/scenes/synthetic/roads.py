"""Synthetic WOMD-style maps: reference-line roads (straight, curve, on-ramp merge) and 4-way intersections."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from magnified.types.roadgraph import FeatureKind, LaneType, MapFeature, RoadEdgeType, RoadLineType
from sim.scenes.synthetic.paths import Path, arc, densify, smoothstep


LANE_STEP_M = 1.0  # [m] lane-centre vertex spacing
EDGE_STEP_M = 1.0  # [m] road-edge vertex spacing
LINE_STEP_M = 2.0  # [m] road-line vertex spacing
REF_STEP_M = 0.5  # [m] reference-line integration step
MPH_PER_MPS = 2.2369362920544


# ----------------------------------------------------------------------------- map features


class MapBuilder:
    """Collects map features and allocates their ids; lane links are added before `features()` freezes them."""

    def __init__(self) -> None:
        self._rows: list[dict] = []
        self.edge_polylines: list[np.ndarray] = []

    def _add(self, kind: FeatureKind, xy: np.ndarray, subtype: int = 0, **extra) -> int:
        fid = len(self._rows) + 1
        pts = np.zeros((len(xy), 3))
        pts[:, :2] = xy
        self._rows.append(dict(id=fid, kind=kind, points=pts, subtype=int(subtype), **extra))
        return fid

    def lane(self, xy: np.ndarray, speed_mps: float, lane_type: LaneType = LaneType.SURFACE_STREET,
             interpolating: bool = False) -> int:
        return self._add(FeatureKind.LANE, densify(xy, LANE_STEP_M), lane_type,
                         speed_limit_mph=round(speed_mps * MPH_PER_MPS, 1), interpolating=interpolating,
                         entry_lanes=[], exit_lanes=[], left_neighbors=[], right_neighbors=[])

    def road_line(self, xy: np.ndarray, line_type: RoadLineType) -> int:
        return self._add(FeatureKind.ROAD_LINE, densify(xy, LINE_STEP_M), line_type)

    def road_edge(self, xy: np.ndarray, edge_type: RoadEdgeType = RoadEdgeType.BOUNDARY) -> int:
        """An edge polyline; the road must lie on its LEFT (WOMD)."""
        pts = densify(xy, EDGE_STEP_M)
        self.edge_polylines.append(pts)
        return self._add(FeatureKind.ROAD_EDGE, pts, edge_type)

    def crosswalk(self, polygon: np.ndarray) -> int:
        return self._add(FeatureKind.CROSSWALK, np.asarray(polygon, np.float64))

    def stop_sign(self, xy: np.ndarray, lanes: list[int]) -> int:
        return self._add(FeatureKind.STOP_SIGN, np.asarray(xy, np.float64).reshape(1, 2),
                         controlled_lanes=tuple(lanes))

    def connect(self, a: int, b: int) -> None:
        """Lane b follows lane a."""
        self._rows[a - 1]["exit_lanes"].append(b)
        self._rows[b - 1]["entry_lanes"].append(a)

    def neighbours(self, left: int, right: int) -> None:
        """Lane `left` runs alongside lane `right`, on its left, in the same direction."""
        self._rows[right - 1]["left_neighbors"].append(left)
        self._rows[left - 1]["right_neighbors"].append(right)

    def features(self) -> tuple[MapFeature, ...]:
        out = []
        for r in self._rows:
            r = dict(r)
            for key in ("entry_lanes", "exit_lanes", "left_neighbors", "right_neighbors"):
                if key in r:
                    r[key] = tuple(r[key])
            out.append(MapFeature(**r))
        return tuple(out)

    def edge_segments(self) -> np.ndarray:
        """(S, 2, 2) [m] consecutive vertex pairs of every road edge."""
        return np.concatenate([np.stack([p[:-1], p[1:]], axis=1) for p in self.edge_polylines])


# ----------------------------------------------------------------------------- reference-line roads


@dataclass(frozen=True)
class ReferenceLine:
    """A road's reference line: u (K,) stations [m] every REF_STEP_M; xy (K, 2) [m]; theta (K,) [rad]."""

    u: np.ndarray
    xy: np.ndarray
    theta: np.ndarray

    @staticmethod
    def from_pieces(pieces: tuple[tuple[float, float, float], ...]) -> "ReferenceLine":
        """pieces: (length [m], curvature at start, at end [1/m]); curvature is linear within a piece."""
        kappa = np.concatenate([np.linspace(k0, k1, max(2, int(round(n / REF_STEP_M))), endpoint=False)
                                for n, k0, k1 in pieces] + [[pieces[-1][2]]])
        step = REF_STEP_M
        theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * step)])
        c, s = np.cos(theta), np.sin(theta)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * step)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * step)])
        return ReferenceLine(np.arange(len(kappa)) * step, np.stack([x, y], 1), theta)

    @property
    def length(self) -> float:
        return float(self.u[-1])

    def point(self, u: np.ndarray, d: np.ndarray) -> np.ndarray:
        """World points (..., 2) at stations u [m] and left offsets d [m]."""
        th = np.interp(u, self.u, self.theta)
        x = np.interp(u, self.u, self.xy[:, 0]) - d * np.sin(th)
        y = np.interp(u, self.u, self.xy[:, 1]) + d * np.cos(th)
        return np.stack([x, y], axis=-1)


@dataclass(frozen=True)
class RampSpec:
    """An on-ramp joining from the right: it meets the main road at u_gore [m] (g0 [m] to the right at u=0),
    runs as an acceleration lane for accel_m [m] and tapers into the rightmost lane over taper_m [m]."""

    u_gore: float
    g0: float
    accel_m: float
    taper_m: float

    @property
    def u_taper0(self) -> float:
        return self.u_gore + self.accel_m

    @property
    def u_taper1(self) -> float:
        return self.u_taper0 + self.taper_m


@dataclass(frozen=True)
class RoadSpec:
    """Cross-section and plan of a reference-line road. Offsets d [m] are left-positive.

    Forward lanes (travelling +u) lie right of the reference line, backward lanes left of it;
    n_back = 0 is a one-way carriageway with a median edge on its left. side_* is the zone between
    the outer lane and the edge: "shoulder", "parking" or "bike" (a bike lane), side_*_w wide [m].
    """

    pieces: tuple[tuple[float, float, float], ...]
    n_fwd: int
    n_back: int
    lane_w: float
    side_fwd: str
    side_fwd_w: float
    side_back: str = "shoulder"
    side_back_w: float = 0.5
    median_w: float = 1.0
    speed_mps: float = 13.0
    freeway: bool = False
    sidewalks: bool = True
    ramp: RampSpec | None = None
    crosswalk_u: float | None = None


@dataclass
class RoadLane:
    """A lane of a reference-line road: d (G,) left offset [m] at every grid station; drivable over
    [u_lo, u_hi]; direction +1 travels +u, -1 travels -u."""

    key: str
    direction: int
    d: np.ndarray
    u_lo: float
    u_hi: float
    speed_mps: float
    feature_ids: list[int] = field(default_factory=list)


@dataclass
class RoadMap:
    """A built road: its map features, edge segments and the geometry traffic needs."""

    spec: RoadSpec
    ref: ReferenceLine
    grid: np.ndarray  # (G,) stations [m] every LANE_STEP_M
    lanes: dict[str, RoadLane]
    features: tuple[MapFeature, ...]
    edges: np.ndarray  # (S, 2, 2)
    parking: list[tuple[float, int]]  # (offset d [m], direction)
    sidewalks: list[float]  # offsets d [m]
    crosswalk_id: int = 0

    def lane_path(self, key: str, to_key: str | None = None, u_change: float = 0.0, change_m: float = 40.0) -> Path:
        """The path along lane `key`, optionally changing to lane `to_key` from station u_change over change_m."""
        lane = self.lanes[key]
        d = lane.d
        lo, hi = lane.u_lo, lane.u_hi
        if to_key is not None:
            other = self.lanes[to_key]
            prog = (self.grid - u_change) * lane.direction
            d = d + (other.d - d) * smoothstep(prog / change_m)
            lo, hi = (lo, other.u_hi) if lane.direction > 0 else (other.u_lo, hi)
        sel = (self.grid >= lo - 1e-9) & (self.grid <= hi + 1e-9)
        u, dd = self.grid[sel], d[sel]
        if lane.direction < 0:
            u, dd = u[::-1], dd[::-1]
        return Path.from_xy(self.ref.point(u, dd), station=u)

    def offset_path(self, d: float, u0: float, u1: float) -> Path:
        """A straight-in-(u, d) path at offset d from station u0 to u1 (either order)."""
        u = np.linspace(u0, u1, max(2, int(abs(u1 - u0) / LANE_STEP_M) + 1))
        return Path.from_xy(self.ref.point(u, np.full_like(u, d)), station=u)


def _ramp_offsets(spec: RoadSpec, grid: np.ndarray) -> np.ndarray:
    """Centre offset (G,) of the on-ramp lane: off to the right, parallel, then tapering into the rightmost lane."""
    r, n, w = spec.ramp, spec.n_fwd, spec.lane_w
    c = r.g0 / r.u_gore ** 2
    g = c * np.clip(r.u_gore - grid, 0.0, None) ** 2
    return -(n + 0.5) * w - g + w * smoothstep((grid - r.u_taper0) / r.taper_m)


def build_road(spec: RoadSpec) -> RoadMap:
    """Features and geometry of a reference-line road (see RoadSpec)."""
    ref = ReferenceLine.from_pieces(spec.pieces)
    grid = np.arange(0.0, ref.length + 1e-9, LANE_STEP_M)
    length = float(grid[-1])
    n, nb, w = spec.n_fwd, spec.n_back, spec.lane_w
    mb = MapBuilder()
    lanes: dict[str, RoadLane] = {}
    for k in range(n):
        lanes[f"fwd{k}"] = RoadLane(f"fwd{k}", +1, np.full_like(grid, -(k + 0.5) * w), 0.0, length, spec.speed_mps)
    for k in range(nb):
        lanes[f"back{k}"] = RoadLane(f"back{k}", -1, np.full_like(grid, (k + 0.5) * w), 0.0, length, spec.speed_mps)
    side = spec.side_fwd_w
    right_edge = np.full_like(grid, -(n * w + side))
    if spec.ramp is not None:
        d_ramp = _ramp_offsets(spec, grid)
        lanes["ramp"] = RoadLane("ramp", +1, d_ramp, 0.0, length, min(spec.speed_mps, 22.0))
        right_edge = d_ramp - 0.5 * w - side
    if spec.side_fwd == "bike":
        lanes["bike"] = RoadLane("bike", +1, np.full_like(grid, -(n * w + 0.5 * side)), 0.0, length, 6.0)
    pt = lambda u, d: ref.point(u, d)  # noqa: E731

    # Lane features, split at common breakpoints so neighbours line up segment by segment.
    cuts = list(np.arange(0.0, length, 70.0)[1:])
    if spec.ramp is not None:
        cuts += [spec.ramp.u_gore, spec.ramp.u_taper1]
    cuts = np.unique(np.concatenate([[0.0], np.round(cuts), [length]]))
    lane_type = LaneType.FREEWAY if spec.freeway else LaneType.SURFACE_STREET
    segments: dict[str, dict[int, int]] = {}
    for key, lane in lanes.items():
        f_hi = spec.ramp.u_taper1 if key == "ramp" else lane.u_hi
        ids: dict[int, int] = {}
        for i in range(len(cuts) - 1):
            a, b = cuts[i], cuts[i + 1]
            if b > f_hi + 1e-6:
                break
            sel = (grid >= a - 1e-9) & (grid <= b + 1e-9)
            xy = pt(grid[sel], lane.d[sel])
            ltype = LaneType.BIKE_LANE if key == "bike" else lane_type
            ids[i] = mb.lane(xy if lane.direction > 0 else xy[::-1], lane.speed_mps, ltype)
        segments[key] = ids
        order = sorted(ids) if lane.direction > 0 else sorted(ids, reverse=True)
        for i, j in zip(order[:-1], order[1:]):
            mb.connect(ids[i], ids[j])
        lane.feature_ids = [ids[i] for i in order]
    for prefix, count in (("fwd", n), ("back", nb)):
        for k in range(count - 1):
            for i, fid in segments[f"{prefix}{k}"].items():
                if i in segments[f"{prefix}{k + 1}"]:
                    mb.neighbours(fid, segments[f"{prefix}{k + 1}"][i])
    if spec.ramp is not None:
        last = max(segments["ramp"])
        mb.connect(segments["ramp"][last], segments[f"fwd{n - 1}"][last + 1])
        for i, fid in segments["ramp"].items():
            if cuts[i] >= spec.ramp.u_gore - 1e-6:
                mb.neighbours(segments[f"fwd{n - 1}"][i], fid)

    # Road lines.
    full = grid
    for k in range(1, n):
        mb.road_line(pt(full, np.full_like(full, -k * w)), RoadLineType.BROKEN_SINGLE_WHITE)
    for k in range(1, nb):
        mb.road_line(pt(full[::-1], np.full_like(full, k * w)), RoadLineType.BROKEN_SINGLE_WHITE)
    centre = RoadLineType.SOLID_DOUBLE_YELLOW if nb else RoadLineType.SOLID_SINGLE_YELLOW
    mb.road_line(pt(full, np.zeros_like(full)), centre)
    if spec.ramp is None:
        if side >= 0.5:
            mb.road_line(pt(full, np.full_like(full, -n * w)), RoadLineType.SOLID_SINGLE_WHITE)
    else:
        r = spec.ramp
        sel = grid <= r.u_gore
        mb.road_line(pt(grid[sel], d_ramp[sel] + 0.5 * w), RoadLineType.SOLID_SINGLE_WHITE)
        sel = (grid >= r.u_gore) & (grid <= r.u_taper0)
        mb.road_line(pt(grid[sel], np.full(sel.sum(), -n * w)), RoadLineType.BROKEN_SINGLE_WHITE)
        mb.road_line(pt(grid, d_ramp - 0.5 * w), RoadLineType.SOLID_SINGLE_WHITE)
    if nb and spec.side_back_w >= 0.5:
        mb.road_line(pt(full[::-1], np.full_like(full, nb * w)), RoadLineType.SOLID_SINGLE_WHITE)

    # Road edges, road on the left: the right edge runs +u, the left edge -u.
    mb.road_edge(pt(grid, right_edge), RoadEdgeType.BOUNDARY)
    left_d = nb * w + spec.side_back_w if nb else spec.median_w
    mb.road_edge(pt(grid[::-1], np.full_like(grid, left_d)),
                 RoadEdgeType.BOUNDARY if nb else RoadEdgeType.MEDIAN)
    if spec.ramp is not None:  # the gore island between the ramp and the main road, traced clockwise
        r = spec.ramp
        c = r.g0 / r.u_gore ** 2
        u_nose = r.u_gore - np.sqrt(1.0 / c)
        top = np.arange(0.0, u_nose, EDGE_STEP_M)
        nose = arc((u_nose, -n * w - 0.5), 0.5, 0.5 * np.pi, -0.5 * np.pi, step=0.25)
        bottom_u = top[::-1]
        bottom_d = -n * w - c * (r.u_gore - bottom_u) ** 2
        island_ud = np.concatenate([np.stack([top, np.full_like(top, -n * w)], 1), nose,
                                    np.stack([bottom_u, bottom_d], 1)])
        mb.road_edge(pt(island_ud[:, 0], island_ud[:, 1]), RoadEdgeType.BOUNDARY)

    parking = []
    if spec.side_fwd == "parking":
        parking.append((-(n * w + 0.5 * side), +1))
    if nb and spec.side_back == "parking":
        parking.append((nb * w + 0.5 * spec.side_back_w, -1))
    sidewalks = [float(right_edge[0]) - 2.0, left_d + 2.0] if spec.sidewalks else []
    cw_id = 0
    if spec.crosswalk_u is not None:
        u0 = spec.crosswalk_u
        corners_ud = [(u0 - 1.5, right_edge[0]), (u0 + 1.5, right_edge[0]), (u0 + 1.5, left_d), (u0 - 1.5, left_d)]
        cw_id = mb.crosswalk(np.array([pt(u, d) for u, d in corners_ud]))
    return RoadMap(spec, ref, grid, lanes, mb.features(), mb.edge_segments(), parking, sidewalks, cw_id)
