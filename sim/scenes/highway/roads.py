"""highway-env road networks as WOMD-style Roadgraphs in the Scene frame (highway-env's y negated).

Frames: see sim.scenes.highway.adapter. `flip` maps highway-env positions to the Scene frame (y negated) and back.

Map. Lanes are sampled at <= 1 m; entry/exit lanes follow the network graph with highway-env's own
`next_lane` rule (same lane index when the next road has as many lanes, else the nearest lane);
left/right neighbours are the lanes at index -1/+1 of the same road that run the same way. Road
lines come from each lane side's LineType (STRIPED -> broken white, CONTINUOUS(_LINE) -> solid
white, NONE -> no line). Road edges (BOUNDARY) are the outline of the union of all lane strips
(shapely): exterior rings counter-clockwise and holes clockwise, so the road is on the LEFT of
every edge (WOMD) and the signed distance to the nearest edge is positive off the road. This
makes every lane side without a neighbouring lane an edge, however the lanes are connected.
Where a lane joins another part-way (roundabout entries and exits) its strip is grown 3 m past
that end to close the notch its square cap leaves; holes under MIN_HOLE_AREA_M2 are seams.
Known limits: at such joins the kerb is a polygonal approximation; the far ends of the network
are cut square (a kerb across the road), so driving past them is off-road. A Scene's map is cut
to a box (highway-v0's road is 10 km long); its edges stop at the box, with no kerb there.
"""
from __future__ import annotations

import numpy as np
import shapely
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork

from magnified.types.roadgraph import FeatureKind, LaneType, MapFeature, RoadEdgeType, RoadLineType, Roadgraph
from magnified.types.frame import wrap_angle

LANE_SPACING_M = 1.0  # [m] lane / line sample spacing
COARSE_SPACING_M = 10.0  # [m] first pass when clipping long lanes to a box
JOIN_EXTENSION_M = 3.0  # [m] lane strips grow this far past ends that join another lane off its ends
JOIN_FLUSH_M = 0.5  # [m] a lane end this close to the next lane's start joins it flush
JOIN_REACH_M = 10.0  # [m] a lane end this far past another lane's ends may still join its side
MIN_HOLE_AREA_M2 = 2.0  # [m^2] smaller holes in the lane union are seams between strips, not islands
UNION_EPS_M = 0.05  # [m] strips are grown by this before the union (closing seams) and shrunk after
MPS_TO_MPH = 1.0 / 0.44704
LINE_TYPE = {LineType.STRIPED: RoadLineType.BROKEN_SINGLE_WHITE, LineType.CONTINUOUS: RoadLineType.SOLID_SINGLE_WHITE,
             LineType.CONTINUOUS_LINE: RoadLineType.SOLID_SINGLE_WHITE}  # highway-env LineType -> WOMD RoadLine
LINE_ID0, EDGE_ID0 = 100_000, 200_000  # feature id bases: lanes are 1..L, lines and edges above


def flip(xy: np.ndarray) -> np.ndarray:
    """highway-env (..., 2) <-> Scene (..., 2): negate y (its own inverse)."""
    out = np.array(xy, dtype=np.float64)
    out[..., 1] *= -1.0
    return out


def lane_xy(lane: AbstractLane, s: np.ndarray, lateral: np.ndarray | float) -> np.ndarray:
    """(N, 2) highway-env positions of lane coordinates (s, lateral) (N,) [m], vectorised."""
    s = np.asarray(s, np.float64)
    lat = np.broadcast_to(np.asarray(lateral, np.float64), s.shape)
    if isinstance(lane, SineLane):
        lat = lat + lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
    if isinstance(lane, StraightLane):  # includes SineLane
        return lane.start + s[:, None] * lane.direction + lat[:, None] * lane.direction_lateral
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        r = lane.radius - lat * lane.direction
        return lane.center + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)
    return np.array([lane.position(float(a), float(b)) for a, b in zip(s, lat)]).reshape(-1, 2)


def _in_box(xy: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    return (xy[:, 0] >= box[0]) & (xy[:, 0] <= box[2]) & (xy[:, 1] >= box[1]) & (xy[:, 1] <= box[3])


def _lane_samples(lane: AbstractLane, box: tuple[float, float, float, float] | None) -> np.ndarray | None:
    """Longitudinal samples [m] at most ~1 m apart, over the part of the lane inside `box` (Scene frame)."""
    lo, hi = 0.0, float(lane.length)
    if box is not None:
        coarse = np.linspace(lo, hi, int(np.ceil(hi / COARSE_SPACING_M)) + 1)
        inside = np.flatnonzero(_in_box(flip(lane_xy(lane, coarse, 0.0)), box))
        if len(inside) == 0:
            return None
        lo, hi = coarse[max(inside[0] - 1, 0)], coarse[min(inside[-1] + 1, len(coarse) - 1)]
    n = max(int(np.ceil((hi - lo) / LANE_SPACING_M)), 1)
    step = np.linalg.norm(np.diff(lane_xy(lane, np.linspace(lo, hi, n + 1), 0.0), axis=0), axis=1).max()
    if step > LANE_SPACING_M:  # s is not arc length on a sine lane
        n = int(np.ceil(n * step / LANE_SPACING_M))
    return np.linspace(lo, hi, n + 1)


def _strip_extensions(network: RoadNetwork, exits: dict[tuple, list]) -> dict[tuple, tuple[float, float]]:
    """{lane: (before_m, after_m)} to grow lane strips by where a lane joins another off its ends.

    A lane that merges into (or leaves) the side of another, like a roundabout entry, ends in a
    square cap that leaves a notch of uncovered road; highway-env itself counts a vehicle as on a
    lane up to 5 m past its ends. Flush joins (end = next lane's start) need nothing, and a lane
    that just ends beside the next one (merge-v0's ramp, a lane change away) keeps its square end.
    """
    def overlaps(point: np.ndarray, lane: AbstractLane, other: AbstractLane) -> bool:
        s, lat = lane.local_coordinates(point)
        reach = 0.5 * (lane.width_at(s) + other.width_at(0.0)) - JOIN_FLUSH_M
        return -JOIN_REACH_M <= s <= lane.length + JOIN_REACH_M and abs(lat) < reach

    out = {index: [0.0, 0.0] for index in exits}
    for index, outs in exits.items():
        a = network.get_lane(index)
        a_end = a.position(a.length, 0.0)
        for e_index in outs:
            e = network.get_lane(e_index)
            e_start = e.position(0.0, 0.0)
            if np.linalg.norm(a_end - e_start) <= JOIN_FLUSH_M:
                continue
            if overlaps(a_end, e, a):
                out[index][1] = JOIN_EXTENSION_M
            if overlaps(e_start, a, e):
                out[e_index][0] = JOIN_EXTENSION_M
    return {k: (a, b) for k, (a, b) in out.items()}


def _exits(network: RoadNetwork, index: tuple) -> list[tuple]:
    """Lanes a vehicle continues onto at the end of `index`, by highway-env's next_lane rule."""
    _from, _to, _id = index
    end = network.get_lane(index).position(network.get_lane(index).length, 0.0)
    out = []
    for next_to in network.graph.get(_to, {}):
        next_id, _ = network.next_lane_given_next_road(_from, _to, _id, next_to, None, end)
        out.append((_to, next_to, next_id))
    return out


def _neighbours(network: RoadNetwork, index: tuple) -> tuple[list[tuple], list[tuple]]:
    """(left, right) same-road neighbours: index -1 is left of travel, +1 right, if running the same way."""
    lane = network.get_lane(index)
    h = lane.heading_at(lane.length / 2)
    left, right = [], []
    for other in network.side_lanes(index):
        o = network.get_lane(other)
        if abs(wrap_angle(o.heading_at(o.length / 2) - h)) < np.pi / 4:
            (left if other[2] < index[2] else right).append(other)
    return left, right


def _ring_pieces(ring: np.ndarray, box: tuple[float, float, float, float] | None) -> list[np.ndarray]:
    """A closed ring (N, 2) as polylines: itself, or its maximal runs of vertices inside `box`."""
    if box is None:
        return [ring]
    inside = _in_box(ring, box)
    if inside.all():
        return [ring]
    pts, mask = ring[:-1], inside[:-1]  # drop the closing duplicate, then start at an outside vertex
    k = int(np.flatnonzero(~mask)[0])
    pts, mask = np.roll(pts, -k, axis=0), np.roll(mask, -k)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [pts[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]


def _road_edges(strips: list[np.ndarray], box) -> list[np.ndarray]:
    """Outline of the union of lane strips (Scene frame), road on the left of every polyline."""
    polys = [shapely.make_valid(shapely.Polygon(s)) for s in strips]
    grown = shapely.union_all([shapely.buffer(p, UNION_EPS_M, join_style="mitre") for p in polys])
    # The buffers drop collinear vertices; put them back (~1 m) so edges can be cut to the box.
    road = shapely.segmentize(shapely.buffer(grown, -UNION_EPS_M, join_style="mitre"), LANE_SPACING_M)
    out = []
    for poly in getattr(road, "geoms", [road]):
        if not isinstance(poly, shapely.Polygon) or poly.is_empty:
            continue
        poly = shapely.geometry.polygon.orient(poly, sign=1.0)  # exterior CCW, holes CW: road on the left
        rings = [poly.exterior] + [r for r in poly.interiors if shapely.Polygon(r).area >= MIN_HOLE_AREA_M2]
        for ring in rings:
            out.extend(_ring_pieces(np.asarray(ring.coords)[:, :2], box))
    return out


def _feature(fid: int, kind: FeatureKind, xy: np.ndarray, **kw) -> MapFeature:
    return MapFeature(id=fid, kind=kind, points=np.concatenate([xy, np.zeros((len(xy), 1))], axis=1), **kw)


def network_roadgraph(network: RoadNetwork, lane_type: LaneType = LaneType.UNDEFINED,
                      box: tuple[float, float, float, float] | None = None, margin_m: float = 20.0) -> Roadgraph:
    """The road network as a Roadgraph in the Scene frame (highway-env's y negated).

    box: (x_min, y_min, x_max, y_max) [m] in the Scene frame, or None for the whole network. Lanes
    are kept over the box grown by margin_m; edges are cut to the box itself, so the square cut
    of the lanes at the grown box never shows up as a kerb. Lane ids are 1 + the lane's position in
    network.lanes_dict() (stable for a network), line ids LINE_ID0 + 2*lane + side, edge ids from EDGE_ID0.
    """
    grown = None if box is None else (box[0] - margin_m, box[1] - margin_m, box[2] + margin_m, box[3] + margin_m)
    indices = list(network.lanes_dict())
    lane_ids = {index: k + 1 for k, index in enumerate(indices)}
    sampled = {}
    for index in indices:
        s = _lane_samples(network.get_lane(index), grown)
        if s is not None:
            sampled[index] = s
    ids = lambda lst: tuple(lane_ids[i] for i in lst if i in sampled)  # noqa: E731
    entries: dict[tuple, list] = {index: [] for index in sampled}
    all_exits = {index: _exits(network, index) for index in indices}
    grow = _strip_extensions(network, all_exits)
    exits = {index: [e for e in all_exits[index] if e in sampled] for index in sampled}
    for index, outs in exits.items():
        for e in outs:
            entries[e].append(index)
    lanes, lines, strips, seen_lines = [], [], [], set()
    for index, s in sampled.items():
        lane = network.get_lane(index)
        before, after = grow[index]
        head = [s[0] - before] if before and s[0] == 0.0 else []
        tail = [s[-1] + after] if after and s[-1] == lane.length else []
        s_strip = np.concatenate([head, s, tail])
        half = 0.5 * np.array([lane.width_at(float(v)) for v in s_strip])
        left, right = (flip(lane_xy(lane, s_strip, d)) for d in (-half, half))  # highway-env's -lateral is left
        strips.append(np.concatenate([left, right[::-1]]))
        cut = slice(len(head), len(s_strip) - len(tail))  # the lane itself, without the strip's growth
        left_n, right_n = _neighbours(network, index)
        lanes.append(_feature(lane_ids[index], FeatureKind.LANE, flip(lane_xy(lane, s, 0.0)), subtype=int(lane_type),
                              entry_lanes=ids(entries[index]), exit_lanes=ids(exits[index]),
                              left_neighbors=ids(left_n), right_neighbors=ids(right_n),
                              speed_limit_mph=float(lane.speed_limit or 0.0) * MPS_TO_MPH))
        for side, xy in enumerate((left[cut], right[cut])):
            kind = LINE_TYPE.get(lane.line_types[side]) if lane.line_types else None
            key = frozenset(tuple(np.round(p, 1)) for p in (xy[0], xy[-1], xy[len(xy) // 2]))
            if kind is None or key in seen_lines:  # a line two lanes share is written once
                continue
            seen_lines.add(key)
            lines.append(_feature(LINE_ID0 + 2 * (lane_ids[index] - 1) + side, FeatureKind.ROAD_LINE, xy,
                                  subtype=int(kind)))
    edges = [_feature(EDGE_ID0 + j, FeatureKind.ROAD_EDGE, xy, subtype=int(RoadEdgeType.BOUNDARY))
             for j, xy in enumerate(_road_edges(strips, box) if strips else [])]
    return Roadgraph(tuple(lanes + lines + edges))
