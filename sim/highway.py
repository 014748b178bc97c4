"""highway-env adapter: road networks and vehicles as Scenes, plan-following ego stepping, WOMD-format recording.

Frames. highway-env draws its world on a screen whose y axis points down, so in its own numbers
a lane's lateral +y (`lane.position(s, +d)`) is the RIGHT of travel, lane 0 of a highway is the
left lane and roundabouts turn clockwise. Read as a right-handed (y-up) frame that world is a
mirror image. Every Scene here is therefore highway-env's world with y negated: positions (x, -y),
headings -h, velocities (vx, -vy). Distances, boxes and overlaps are unchanged; traffic keeps to
the right, roundabouts turn counter-clockwise, and +y is left of travel, as in WOMD.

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

Time. The adapter steps 0.1 s per step (simulation_frequency a multiple of 10 Hz, policy 10 Hz)
by calling `road.act(); road.step(dt)` itself, plus the env's own per-step hook (intersection-v0
spawns and removes vehicles). highway-env keeps no history, so the adapter records the last
1 s (11 steps) itself. A live Scene has 91 steps like WOMD, current_time_index 10, only steps
0..10 valid, and a route that follows the ego's lane centres at its current speed.
"""
from __future__ import annotations

import dataclasses
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterator

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
import shapely
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Landmark, Obstacle

from magnified.route import build_route
from magnified.scene import (FeatureKind, Frame, LaneType, MapFeature, ObjectType, RoadEdgeType, Roadgraph,
                             Route, Scene, Tracks, wrap_angle)
from magnified.trajectory_text import upsample
from sim.dynamics import get_dynamics

STEP_S = 0.1  # [s] one adapter step (WOMD's 10 Hz)
NUM_STEPS = 91  # WOMD scenario length
CURRENT_INDEX = 10  # WOMD current time index: 1 s of history
LANE_SPACING_M = 1.0  # [m] lane / line sample spacing
COARSE_SPACING_M = 10.0  # [m] first pass when clipping long lanes to a box
JOIN_EXTENSION_M = 3.0  # [m] lane strips grow this far past ends that join another lane off its ends
JOIN_FLUSH_M = 0.5  # [m] a lane end this close to the next lane's start joins it flush
JOIN_REACH_M = 10.0  # [m] a lane end this far past another lane's ends may still join its side
MIN_HOLE_AREA_M2 = 2.0  # [m^2] smaller holes in the lane union are seams between strips, not islands
UNION_EPS_M = 0.05  # [m] strips are grown by this before the union (closing seams) and shrunk after
VEHICLE_HEIGHT_M = 1.5  # [m] highway-env vehicles are flat; WOMD wants a height
MIN_ROUTE_SPEED = 2.0  # [m/s] a live route advances at least this fast along the lanes
MPS_TO_MPH = 1.0 / 0.44704
LINE_TYPE = {LineType.STRIPED: 1, LineType.CONTINUOUS: 2, LineType.CONTINUOUS_LINE: 2}  # -> WOMD RoadLine
LINE_ID0, EDGE_ID0 = 100_000, 200_000  # feature id bases: lanes are 1..L, lines and edges above
EGO_TRACK_ID = 0

# highway-env's intersection-v0 rewrites these IDMVehicle class attributes when it builds its
# traffic; they are restored before every reset so each episode depends on its seed alone. (Live
# adapters of intersection-v0 and another env stepped in turn in one process still share them.)
_IDM_DEFAULTS = {k: getattr(IDMVehicle, k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}


def _intersection_step(env) -> None:
    """What IntersectionEnv.step does after simulating: drop vehicles that left, maybe spawn one."""
    env._clear_vehicles()
    env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])


@dataclass(frozen=True)
class EnvSpec:
    lane_type: LaneType
    after_step: Callable | None = None  # env-specific work its own step() does after simulating


ENVS: dict[str, EnvSpec] = {
    "highway-v0": EnvSpec(LaneType.FREEWAY),
    "merge-v0": EnvSpec(LaneType.FREEWAY),
    "roundabout-v0": EnvSpec(LaneType.SURFACE_STREET),
    "intersection-v0": EnvSpec(LaneType.SURFACE_STREET, _intersection_step),
}


def env_spec(env_id: str) -> EnvSpec:
    if env_id not in ENVS:
        raise ValueError(f"unsupported highway-env id {env_id!r} (supported: {', '.join(ENVS)})")
    return ENVS[env_id]


def flip(xy: np.ndarray) -> np.ndarray:
    """highway-env (..., 2) <-> Scene (..., 2): negate y (its own inverse)."""
    out = np.array(xy, dtype=np.float64)
    out[..., 1] *= -1.0
    return out


# ----------------------------------------------------------------------------- map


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
            lines.append(_feature(LINE_ID0 + 2 * (lane_ids[index] - 1) + side, FeatureKind.ROAD_LINE, xy, subtype=kind))
    edges = [_feature(EDGE_ID0 + j, FeatureKind.ROAD_EDGE, xy, subtype=int(RoadEdgeType.BOUNDARY))
             for j, xy in enumerate(_road_edges(strips, box) if strips else [])]
    return Roadgraph(tuple(lanes + lines + edges))


# ----------------------------------------------------------------------------- ego and env


class AdapterEgo(IDMVehicle):
    """The controlled vehicle: highway-env's IDM/MOBIL driver until given a plan, then exactly the plan.

    In plan mode each road step pops the next queued pose (x, y, heading, speed), in highway-env
    coordinates; collisions set `crashed` as for any vehicle, but the ego is never pushed.
    """

    plan_mode: bool = False

    def queue_poses(self, poses: np.ndarray) -> None:
        self.plan_mode = True
        self._poses = deque(map(tuple, np.asarray(poses, np.float64)))

    def act(self, action=None) -> None:
        if not self.plan_mode:
            super().act(action)

    def step(self, dt: float) -> None:
        if not self.plan_mode:
            return super().step(dt)
        if not self._poses:
            raise RuntimeError("AdapterEgo: road stepped with no plan pose queued")
        x, y, heading, speed = self._poses.popleft()
        self.position = np.array([x, y], np.float64)
        self.heading, self.speed = float(heading), float(speed)
        if self.impact is not None:  # a collision highway-env resolves by pushing: record it, don't push
            self.crashed, self.impact = True, None
        self.timer += dt
        self.on_state_update()

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        if not self.plan_mode:
            return super().predict_trajectory_constant_speed(times)
        return [self.position + self.velocity * t for t in times], [self.heading] * len(times)


def make_env(env_id: str, config_overrides: dict | None = None):
    """The unwrapped highway-env env, 10 Hz policy steps, rendering off."""
    env_spec(env_id)  # rejects unsupported ids
    config = {"simulation_frequency": 10, "policy_frequency": 10, "offscreen_rendering": True}
    config.update(config_overrides or {})
    sim_hz = config["simulation_frequency"]
    if sim_hz % 10 != 0 or sim_hz <= 0:
        raise ValueError(f"{env_id}: simulation_frequency must be a positive multiple of 10 Hz, got {sim_hz}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # "merge-v0 is out of date"
        env = gym.make(env_id, render_mode=None, config=config, disable_env_checker=True)
    return env


def reset_env(env, seed: int):
    """Reset with `seed` and put an AdapterEgo (IDM-driven for now) in place of the controlled vehicle."""
    for name, value in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, name, value)
    env.reset(seed=int(seed))
    u = env.unwrapped
    old = u.vehicle
    ego = AdapterEgo.create_from(old)
    u.road.vehicles[u.road.vehicles.index(old)] = ego
    u.controlled_vehicles = [ego]
    return ego


def advance(env) -> None:
    """One 0.1 s step of the whole road (and the env's own per-step work)."""
    u = env.unwrapped
    sim_hz = u.config["simulation_frequency"]
    for _ in range(sim_hz // 10):
        u.road.act()
        u.road.step(1.0 / sim_hz)
        u.steps += 1
    u.time += STEP_S
    after_step = env_spec(u.spec.id).after_step
    if after_step is not None:
        after_step(u)


# ----------------------------------------------------------------------------- tracks


@dataclass(frozen=True)
class Snapshot:
    """All road objects at one step: ids (K,) int64; state (K, 6) [x, y, heading, speed, length, width]
    in the Scene frame [m, rad, m/s]; object_type (K,) int8; time_s [s]; ego crashed / on_road flags."""

    ids: np.ndarray
    state: np.ndarray
    object_type: np.ndarray
    time_s: float
    crashed: bool
    on_road: bool


class TrackIds:
    """Stable WOMD track ids for one episode: the ego is EGO_TRACK_ID, others numbered as first seen."""

    def __init__(self) -> None:
        self._ids: dict[int, tuple[object, int]] = {}

    def of(self, obj, ego) -> int:
        if obj is ego:
            return EGO_TRACK_ID
        if id(obj) not in self._ids:  # keeping obj alive keeps id(obj) unique
            self._ids[id(obj)] = (obj, len(self._ids) + 1)
        return self._ids[id(obj)][1]


def snapshot(env, ego, track_ids: TrackIds) -> Snapshot:
    road = env.unwrapped.road
    objs = [o for o in road.vehicles + road.objects if not isinstance(o, Landmark)]
    state = np.array([[o.position[0], -o.position[1], -o.heading, o.speed, o.LENGTH, o.WIDTH] for o in objs],
                     np.float64).reshape(-1, 6)
    state[:, 2] = wrap_angle(state[:, 2])
    kinds = [ObjectType.OTHER if isinstance(o, Obstacle) else ObjectType.VEHICLE for o in objs]
    return Snapshot(np.array([track_ids.of(o, ego) for o in objs], np.int64), state, np.array(kinds, np.int8),
                    float(env.unwrapped.time), bool(ego.crashed), bool(ego.on_road))


def tracks_from_snapshots(snaps: list[Snapshot], num_steps: int, first_index: int, agent_radius_m: float) -> Tracks:
    """Tracks (A, num_steps) with snaps[k] at step first_index + k; rows sorted by id (the ego first).

    Objects that never come within agent_radius_m of the ego are left out.
    """
    all_ids = np.unique(np.concatenate([s.ids for s in snaps]))
    row = {int(i): r for r, i in enumerate(all_ids)}
    a = len(all_ids)
    cols = np.zeros((6, a, num_steps))
    valid = np.zeros((a, num_steps), bool)
    kind = np.zeros(a, np.int8)
    for k, s in enumerate(snaps):
        rows = np.array([row[int(i)] for i in s.ids], np.int64)
        cols[:, rows, first_index + k] = s.state.T
        valid[rows, first_index + k] = True
        kind[rows] = s.object_type
    x, y, heading, speed, length, width = cols
    ego = row[EGO_TRACK_ID]
    both = valid & valid[ego]
    dist = np.where(both, np.hypot(x - x[ego], y - y[ego]), np.inf).min(axis=1)
    keep = np.flatnonzero(dist <= agent_radius_m)
    f32 = lambda v: np.where(valid, v, 0.0).astype(np.float32)[keep]  # noqa: E731
    return Tracks(x=np.where(valid, x, 0.0)[keep], y=np.where(valid, y, 0.0)[keep], z=np.zeros((len(keep), num_steps)),
                  heading=f32(heading), vx=f32(speed * np.cos(heading)), vy=f32(speed * np.sin(heading)),
                  length=f32(length), width=f32(width), height=f32(np.full_like(x, VEHICLE_HEIGHT_M)),
                  valid=valid[keep], object_type=kind[keep], ids=all_ids[keep].astype(np.int64))


# ----------------------------------------------------------------------------- live adapter


@dataclass(frozen=True)
class PlanStep:
    """What step_plan did over S 10 Hz steps, Scene frame: ego_xy (S, 2) [m] and ego_heading (S,) [rad]
    read back from highway-env after each step; crashed (S,) bool and on_road (S,) bool, highway-env's own."""

    ego_xy: np.ndarray
    ego_heading: np.ndarray
    crashed: np.ndarray
    on_road: np.ndarray


class HighwayAdapter:
    """One live highway-env episode as Scenes, with a plan-following ego and IDM traffic.

    `reset` lets highway-env's IDM/MOBIL drive the ego for `warmup_steps` steps so the first Scene
    already has up to 1 s of history. `step_plan` then drives the ego exactly along plans.
    """

    def __init__(self, env_id: str, seed: int, config_overrides: dict | None = None, *,
                 warmup_steps: int = CURRENT_INDEX, map_radius_m: float = 200.0, agent_radius_m: float = 100.0):
        self.env_id, self.spec = env_id, env_spec(env_id)
        self.env = make_env(env_id, config_overrides)
        self.warmup_steps, self.map_radius_m, self.agent_radius_m = warmup_steps, map_radius_m, agent_radius_m
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        self.ego = reset_env(self.env, self.seed)
        self._ids = TrackIds()
        self._history: deque[Snapshot] = deque(maxlen=CURRENT_INDEX + 1)  # the last 1 s
        self._map: tuple[np.ndarray, Roadgraph] | None = None
        self.num_steps = 0
        self._history.append(snapshot(self.env, self.ego, self._ids))
        self.step_idm(self.warmup_steps)

    @property
    def crashed(self) -> bool:
        """highway-env's own collision flag of the ego."""
        return bool(self.ego.crashed)

    @property
    def on_road(self) -> bool:
        """highway-env's own on-road test of the ego (inside its closest lane)."""
        return bool(self.ego.on_road)

    @property
    def time_s(self) -> float:
        return float(self.env.unwrapped.time)

    def ego_pose(self) -> np.ndarray:
        """(4,) [x, y, heading, speed] of the ego now, Scene frame [m, rad, m/s]."""
        e = self.ego
        return np.array([e.position[0], -e.position[1], float(wrap_angle(-e.heading)), e.speed], np.float64)

    def _advance(self) -> None:
        advance(self.env)
        self.num_steps += 1
        self._history.append(snapshot(self.env, self.ego, self._ids))

    def step_idm(self, num_steps: int = 1) -> None:
        """Let highway-env's IDM/MOBIL drive the ego for num_steps steps of 0.1 s."""
        if self.ego.plan_mode:
            self.ego.plan_mode, self.ego.target_lane_index = False, self.ego.lane_index
        for _ in range(num_steps):
            self._advance()

    def step_plan(self, plan_xy: np.ndarray, plan_hz: float = 10.0, num_steps: int | None = None,
                  dynamics: str = "waypoint") -> PlanStep:
        """Drive the ego along plan_xy (N, 2) [m], in its frame now, for num_steps 0.1 s steps (default all).

        Waypoint k is at (k + 1) / plan_hz s; the plan starts at the ego (0, 0) now and is upsampled
        linearly to 10 Hz (magnified.trajectory_text.upsample). With the default "waypoint" dynamics
        the ego sits exactly on each 10 Hz point, heading along the plan's tangent (sim.dynamics).
        The other vehicles run highway-env's IDM and see the ego where it is after each step.
        """
        plan = np.asarray(plan_xy, np.float64).reshape(-1, 2)
        if len(plan) == 0 or not np.all(np.isfinite(plan)):
            raise ValueError(f"step_plan: plan_xy must be a non-empty finite (N, 2) array, got shape {plan.shape}")
        up = upsample(plan, plan_hz, 1.0 / STEP_S)  # (M, 2) ego frame, 10 Hz
        n = len(up) if num_steps is None else int(num_steps)
        if not 1 <= n <= len(up):
            raise ValueError(f"step_plan: num_steps must be in 1..{len(up)} for this plan, got {n}")
        pose0 = self.ego_pose()
        world = Frame((pose0[0], pose0[1]), pose0[2]).to_world(up[:n])  # (n, 2) Scene frame
        roll = get_dynamics(dynamics)(world[None], pose0[None], STEP_S)
        poses = np.concatenate([pose0[None], np.stack([roll.xy[0, :, 0], roll.xy[0, :, 1], roll.heading[0],
                                                       roll.speed[0]], axis=-1)])  # (n+1, 4)
        sub = self.env.unwrapped.config["simulation_frequency"] // 10
        frac = (np.arange(sub) + 1.0) / sub  # road sub-steps within each 0.1 s step
        xy = poses[:-1, None, :2] + frac[None, :, None] * (poses[1:, None, :2] - poses[:-1, None, :2])  # (n, sub, 2)
        rest = np.broadcast_to(poses[1:, None, 2:], (n, sub, 2))
        queued = np.concatenate([xy, rest], axis=-1).reshape(-1, 4)  # (n * sub, 4) Scene frame
        queued[:, 1:3] *= -1.0  # -> highway-env: y and heading negated
        self.ego.queue_poses(queued)
        pose, crashed, on_road = np.zeros((n, 4)), np.zeros(n, bool), np.zeros(n, bool)
        for i in range(n):
            self._advance()
            pose[i], crashed[i], on_road[i] = self.ego_pose(), self.crashed, self.on_road
        return PlanStep(pose[:, :2], pose[:, 2], crashed, on_road)

    def _roadgraph(self) -> Roadgraph:
        """The map around the ego, rebuilt only when the ego has moved a quarter of map_radius_m."""
        centre = self.ego_pose()[:2]
        if self._map is None or np.hypot(*(centre - self._map[0])) > 0.25 * self.map_radius_m:
            r = self.map_radius_m
            box = (centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r)
            self._map = (centre, network_roadgraph(self.env.unwrapped.road.network, self.spec.lane_type, box))
        return self._map[1]

    def _route(self, num_points: int = NUM_STEPS - CURRENT_INDEX - 1) -> Route:
        """Lane centres ahead of the ego at its current speed (10 Hz), along its planned roads if any."""
        net, ego = self.env.unwrapped.road.network, self.ego
        index = ego.lane_index
        route = list(ego.route or [])
        on = [k for k, r in enumerate(route) if r[:2] == index[:2]]
        route = route[on[0]:] if on else None
        lane = net.get_lane(index)
        s = lane.local_coordinates(ego.position)[0]
        step = max(float(ego.speed), MIN_ROUTE_SPEED) * STEP_S
        xy, valid = np.zeros((num_points, 2)), np.zeros(num_points, bool)
        for k in range(num_points):
            s += step
            while s > lane.length:
                nxt = net.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
                if nxt == index:  # the network ends here
                    break
                # Carry on from where the lane's end projects onto the next (not its start: a roundabout
                # entry joins the ring part-way along a ring lane).
                end, over = lane.position(lane.length, 0.0), s - lane.length
                index, lane = nxt, net.get_lane(nxt)
                s = lane.local_coordinates(end)[0] + over
            if s > lane.length:
                break
            xy[k], valid[k] = flip(lane.position(s, 0.0)), True
        return Route(xy, valid)

    def scene(self) -> Scene:
        """The current state as a Scene (Scene frame = world): 91 steps, index 10 now, the past 1 s valid."""
        snaps = list(self._history)
        tracks = tracks_from_snapshots(snaps, NUM_STEPS, CURRENT_INDEX - (len(snaps) - 1), self.agent_radius_m)
        times = snaps[-1].time_s + (np.arange(NUM_STEPS) - CURRENT_INDEX) * STEP_S
        scene = Scene(scenario_id=f"{self.env_id}-seed{self.seed}-step{self.num_steps:05d}", timestamps_s=times,
                      current_time_index=CURRENT_INDEX, sdc_index=0, tracks=tracks, roadgraph=self._roadgraph(),
                      route=self._route())
        scene.validate()
        return scene

    def close(self) -> None:
        self.env.close()


# ----------------------------------------------------------------------------- recording


def record_episode(env, env_id: str, episode_seed: int, num_steps: int = NUM_STEPS, map_margin_m: float = 100.0,
                   agent_radius_m: float = 100.0, scenario_id: str | None = None) -> Scene | None:
    """One episode driven by highway-env's IDM/MOBIL ego as a WOMD-format Scene, or None when the ego
    crashed or left the road (highway-env's own flags), which stops the episode at once."""
    ego = reset_env(env, episode_seed)
    ids = TrackIds()
    snaps = [snapshot(env, ego, ids)]
    for _ in range(num_steps - 1):
        if snaps[-1].crashed or not snaps[-1].on_road:
            return None
        advance(env)
        snaps.append(snapshot(env, ego, ids))
    if snaps[-1].crashed or not snaps[-1].on_road:
        return None
    tracks = tracks_from_snapshots(snaps, num_steps, 0, agent_radius_m)
    ego_xy = tracks.xy[0]
    lo, hi = ego_xy.min(axis=0) - map_margin_m, ego_xy.max(axis=0) + map_margin_m
    roadgraph = network_roadgraph(env.unwrapped.road.network, env_spec(env_id).lane_type, (*lo, *hi))
    scene = Scene(scenario_id=scenario_id or f"{env_id}-episode{episode_seed}",
                  timestamps_s=np.arange(num_steps) * STEP_S, current_time_index=CURRENT_INDEX, sdc_index=0,
                  tracks=tracks, roadgraph=roadgraph)
    scene = dataclasses.replace(scene, route=build_route(scene))
    scene.validate()
    return scene


def record_scenes(env_id: str, num_scenes: int, seed: int, config_overrides: dict | None = None, *,
                  num_steps: int = NUM_STEPS, max_attempts: int | None = None,
                  map_margin_m: float = 100.0, agent_radius_m: float = 100.0) -> Iterator[Scene]:
    """num_scenes clean 91-step scenes (10 Hz, current index 10) of env_id, deterministic per seed.

    Episode k of the attempt sequence uses env seed seed * 1_000_003 + k; episodes where the ego
    crashes or leaves the road are skipped. Raises RuntimeError after max_attempts (default
    10 * num_scenes + 10) tries without enough clean episodes.
    """
    if num_steps <= CURRENT_INDEX:
        raise ValueError(f"record_scenes: num_steps must exceed {CURRENT_INDEX}, got {num_steps}")
    env = make_env(env_id, config_overrides)
    limit = max_attempts if max_attempts is not None else 10 * num_scenes + 10
    made = attempt = 0
    try:
        while made < num_scenes:
            if attempt >= limit:
                raise RuntimeError(f"record_scenes({env_id!r}, seed={seed}): only {made} of {num_scenes} episodes "
                                   f"kept the ego crash-free and on the road in {attempt} attempts")
            episode_seed = seed * 1_000_003 + attempt
            attempt += 1
            scene = record_episode(env, env_id, episode_seed, num_steps, map_margin_m, agent_radius_m,
                                   scenario_id=f"{env_id}-seed{seed}-{made:05d}")
            if scene is not None:
                made += 1
                yield scene
    finally:
        env.close()
