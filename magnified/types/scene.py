"""The Scene data type every part of the system consumes: tracks, roadgraph, route, frames."""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class ObjectType(IntEnum):
    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class FeatureKind(IntEnum):
    LANE = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    STOP_SIGN = 4
    CROSSWALK = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7


class LaneType(IntEnum):
    UNDEFINED = 0
    FREEWAY = 1
    SURFACE_STREET = 2
    BIKE_LANE = 3


class RoadLineType(IntEnum):
    """WOMD RoadLine.type."""

    UNKNOWN = 0
    BROKEN_SINGLE_WHITE = 1
    SOLID_SINGLE_WHITE = 2
    SOLID_DOUBLE_WHITE = 3
    BROKEN_SINGLE_YELLOW = 4
    BROKEN_DOUBLE_YELLOW = 5
    SOLID_SINGLE_YELLOW = 6
    SOLID_DOUBLE_YELLOW = 7
    PASSING_DOUBLE_YELLOW = 8


class RoadEdgeType(IntEnum):
    UNKNOWN = 0
    BOUNDARY = 1
    MEDIAN = 2


class SceneError(ValueError):
    """A Scene (or one of its parts) breaks its documented shapes or invariants."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise SceneError(msg)


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """A rigid 2-D frame: `origin_xy` (2,) [m] and `yaw` [rad] of the frame in world coordinates.

    `to_local` maps world points into this frame (+x along yaw, +y to its left);
    `to_world` is its inverse. The identity frame is the world frame.
    """

    origin_xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s], [s, c]])  # local -> world

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world [m] -> (..., 2) local [m]."""
        return (np.asarray(xy, dtype=np.float64) - np.asarray(self.origin_xy)) @ self.rotation

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) local [m] -> (..., 2) world [m]."""
        return np.asarray(xy, dtype=np.float64) @ self.rotation.T + np.asarray(self.origin_xy)

    def rotate_to_local(self, v: np.ndarray) -> np.ndarray:
        """Rotate (..., 2) vectors (velocities) into the frame."""
        return np.asarray(v, dtype=np.float64) @ self.rotation

    def heading_to_local(self, heading: np.ndarray) -> np.ndarray:
        """World heading [rad] -> local heading wrapped to (-pi, pi]."""
        return wrap_angle(np.asarray(heading) - self.yaw)

    def compose(self, inner: "Frame") -> "Frame":
        """The frame `inner`, given in this frame's coordinates, expressed in world coordinates."""
        origin = self.to_world(np.asarray(inner.origin_xy))
        return Frame((float(origin[0]), float(origin[1])), float(wrap_angle(self.yaw + inner.yaw)))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)


# ----------------------------------------------------------------------------- tracks


@dataclass(frozen=True)
class Tracks:
    """Object tracks over time. A objects, T time steps, in the scene's frame.

    x, y, z        (A, T) float64 [m]
    heading        (A, T) float32 [rad], counter-clockwise from +x
    vx, vy         (A, T) float32 [m/s]
    length, width, height (A, T) float32 [m]
    valid          (A, T) bool; every other value is meaningless where valid is False
    object_type    (A,)   int8, ObjectType
    ids            (A,)   int64, WOMD track ids
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    valid: np.ndarray
    object_type: np.ndarray
    ids: np.ndarray

    @property
    def num_objects(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[1])

    @property
    def xy(self) -> np.ndarray:
        """(A, T, 2) float64 [m]."""
        return np.stack([self.x, self.y], axis=-1)

    @property
    def velocity(self) -> np.ndarray:
        """(A, T, 2) float32 [m/s]."""
        return np.stack([self.vx, self.vy], axis=-1)

    @property
    def speed(self) -> np.ndarray:
        """(A, T) float32 [m/s]."""
        return np.hypot(self.vx, self.vy)

    def validate(self) -> None:
        a, t = self.x.shape if self.x.ndim == 2 else (-1, -1)
        _check(self.x.ndim == 2, f"Tracks.x must be (A, T), got {self.x.shape}")
        for name in ("y", "z", "heading", "vx", "vy", "length", "width", "height", "valid"):
            arr = getattr(self, name)
            _check(arr.shape == (a, t), f"Tracks.{name} must be {(a, t)}, got {arr.shape}")
        _check(self.valid.dtype == np.bool_, f"Tracks.valid must be bool, got {self.valid.dtype}")
        _check(self.object_type.shape == (a,), f"Tracks.object_type must be ({a},), got {self.object_type.shape}")
        _check(self.ids.shape == (a,), f"Tracks.ids must be ({a},), got {self.ids.shape}")
        for name in ("x", "y", "heading", "vx", "vy", "length", "width"):
            vals = getattr(self, name)[self.valid]
            _check(bool(np.all(np.isfinite(vals))), f"Tracks.{name} holds NaN or inf at valid steps")
        _check(bool(np.all(self.length[self.valid] >= 0)), "Tracks.length must be >= 0")
        _check(bool(np.all(self.width[self.valid] >= 0)), "Tracks.width must be >= 0")

    def in_frame(self, frame: Frame) -> "Tracks":
        """These tracks with positions, headings and velocities expressed in `frame` (world -> frame)."""
        xy = frame.to_local(self.xy)
        v = frame.rotate_to_local(self.velocity)
        return dataclasses.replace(
            self,
            x=xy[..., 0], y=xy[..., 1],
            heading=frame.heading_to_local(self.heading).astype(np.float32),
            vx=v[..., 0].astype(np.float32), vy=v[..., 1].astype(np.float32),
        )

    def select(self, index: np.ndarray | slice) -> "Tracks":
        """A subset of objects."""
        return Tracks(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)})

    @staticmethod
    def empty(num_objects: int, num_steps: int) -> "Tracks":
        a, t = num_objects, num_steps
        z64 = lambda: np.zeros((a, t), np.float64)  # noqa: E731
        z32 = lambda: np.zeros((a, t), np.float32)  # noqa: E731
        return Tracks(x=z64(), y=z64(), z=z64(), heading=z32(), vx=z32(), vy=z32(), length=z32(),
                      width=z32(), height=z32(), valid=np.zeros((a, t), bool),
                      object_type=np.zeros(a, np.int8), ids=np.zeros(a, np.int64))


# ----------------------------------------------------------------------------- roadgraph


@dataclass(frozen=True)
class MapFeature:
    """One WOMD map feature as a typed polyline (or polygon, or point).

    id             WOMD feature id
    kind           FeatureKind
    subtype        LaneType / RoadLine type (0-8) / RoadEdgeType; 0 where not applicable
    points         (N, 3) float64 [m]: polyline vertices in order; a stop sign's single position;
                   a crosswalk / speed bump / driveway polygon's vertices
    entry_lanes, exit_lanes, left_neighbors, right_neighbors: lane ids (lanes only)
    speed_limit_mph, interpolating: lane attributes
    controlled_lanes: lane ids a stop sign controls

    Road edges keep the road on their left (WOMD's convention).
    """

    id: int
    kind: FeatureKind
    points: np.ndarray
    subtype: int = 0
    entry_lanes: tuple[int, ...] = ()
    exit_lanes: tuple[int, ...] = ()
    left_neighbors: tuple[int, ...] = ()
    right_neighbors: tuple[int, ...] = ()
    speed_limit_mph: float = 0.0
    interpolating: bool = False
    controlled_lanes: tuple[int, ...] = ()

    def validate(self) -> None:
        _check(self.points.ndim == 2 and self.points.shape[1] == 3,
               f"MapFeature {self.id}: points must be (N, 3), got {self.points.shape}")
        _check(bool(np.all(np.isfinite(self.points))), f"MapFeature {self.id}: points hold NaN or inf")

    def in_frame(self, frame: Frame) -> "MapFeature":
        pts = self.points.copy()
        pts[:, :2] = frame.to_local(self.points[:, :2])
        return dataclasses.replace(self, points=pts)


@dataclass(frozen=True)
class Roadgraph:
    """All map features of a scene, plus flat vectorised views for metrics and rasters.

    features   tuple of MapFeature, in file order
    """

    features: tuple[MapFeature, ...] = ()

    def validate(self) -> None:
        ids = [f.id for f in self.features]
        _check(len(ids) == len(set(ids)), "Roadgraph: duplicate feature ids")
        for f in self.features:
            f.validate()

    def of_kind(self, kind: FeatureKind) -> list[MapFeature]:
        return [f for f in self.features if f.kind == kind]

    @functools.cached_property
    def by_id(self) -> dict[int, MapFeature]:
        return {f.id: f for f in self.features}

    def segments(self, kind: FeatureKind) -> np.ndarray:
        """(S, 2, 2) float64 [m]: consecutive vertex pairs of every polyline of `kind`."""
        return _segments(self, kind)

    def points(self, kind: FeatureKind) -> tuple[np.ndarray, np.ndarray]:
        """Flat (P, 2) float64 [m] vertices of every feature of `kind`, and (P,) feature ids."""
        return _points(self, kind)

    def in_frame(self, frame: Frame) -> "Roadgraph":
        return Roadgraph(tuple(f.in_frame(frame) for f in self.features))


def _segments(rg: Roadgraph, kind: FeatureKind) -> np.ndarray:
    cache = rg.__dict__.setdefault("_segment_cache", {})
    if kind not in cache:
        parts = [np.stack([f.points[:-1, :2], f.points[1:, :2]], axis=1)
                 for f in rg.of_kind(kind) if len(f.points) >= 2]
        cache[kind] = np.concatenate(parts) if parts else np.zeros((0, 2, 2))
    return cache[kind]


def _points(rg: Roadgraph, kind: FeatureKind) -> tuple[np.ndarray, np.ndarray]:
    cache = rg.__dict__.setdefault("_point_cache", {})
    if kind not in cache:
        feats = rg.of_kind(kind)
        xy = np.concatenate([f.points[:, :2] for f in feats]) if feats else np.zeros((0, 2))
        ids = np.concatenate([np.full(len(f.points), f.id, np.int64) for f in feats]) if feats else np.zeros(0, np.int64)
        cache[kind] = (xy, ids)
    return cache[kind]


# ----------------------------------------------------------------------------- traffic lights


@dataclass(frozen=True)
class TrafficLights:
    """WOMD dynamic map states. T time steps, L lane-state slots.

    lane_id  (T, L) int64; state (T, L) int8 (WOMD TrafficSignalState 0-8)
    stop_xy  (T, L, 2) float64 [m]; valid (T, L) bool
    """

    lane_id: np.ndarray
    state: np.ndarray
    stop_xy: np.ndarray
    valid: np.ndarray

    @staticmethod
    def empty(num_steps: int) -> "TrafficLights":
        return TrafficLights(np.zeros((num_steps, 0), np.int64), np.zeros((num_steps, 0), np.int8),
                             np.zeros((num_steps, 0, 2)), np.zeros((num_steps, 0), bool))

    def validate(self, num_steps: int) -> None:
        t = num_steps
        _check(self.lane_id.ndim == 2 and self.lane_id.shape[0] == t,
               f"TrafficLights.lane_id must be ({t}, L), got {self.lane_id.shape}")
        l_ = self.lane_id.shape[1]
        _check(self.state.shape == (t, l_), "TrafficLights.state shape mismatch")
        _check(self.stop_xy.shape == (t, l_, 2), "TrafficLights.stop_xy shape mismatch")
        _check(self.valid.shape == (t, l_), "TrafficLights.valid shape mismatch")

    def in_frame(self, frame: Frame) -> "TrafficLights":
        return dataclasses.replace(self, stop_xy=frame.to_local(self.stop_xy))


# ----------------------------------------------------------------------------- route


@dataclass(frozen=True)
class Route:
    """The SDC's route: xy (R, 2) float64 [m] in the scene's frame, valid (R,) bool."""

    xy: np.ndarray
    valid: np.ndarray

    def validate(self) -> None:
        _check(self.xy.ndim == 2 and self.xy.shape[1] == 2, f"Route.xy must be (R, 2), got {self.xy.shape}")
        _check(self.valid.shape == (self.xy.shape[0],), "Route.valid must be (R,)")
        _check(bool(np.all(np.isfinite(self.xy[self.valid]))), "Route.xy holds NaN or inf")

    def in_frame(self, frame: Frame) -> "Route":
        return Route(frame.to_local(self.xy), self.valid)


# ----------------------------------------------------------------------------- scene


@dataclass(frozen=True)
class Scene:
    """One driving scene (a WOMD Scenario), in the frame `frame` (world frame = identity).

    scenario_id          str
    timestamps_s         (T,) float64 [s]; WOMD: 91 steps at 10 Hz
    current_time_index   int; WOMD: 10 (1 s of history)
    sdc_index            int, row of the self-driving car in `tracks`
    tracks               Tracks (A, T)
    roadgraph            Roadgraph
    traffic_lights       TrafficLights (T, L)
    route                Route or None; see magnified.types.route.build_route
    objects_of_interest  track ids; tracks_to_predict: (track_index, difficulty) pairs
    frame                where this scene's coordinates sit in world coordinates
    """

    scenario_id: str
    timestamps_s: np.ndarray
    current_time_index: int
    sdc_index: int
    tracks: Tracks
    roadgraph: Roadgraph
    traffic_lights: TrafficLights | None = None
    route: Route | None = None
    objects_of_interest: tuple[int, ...] = ()
    tracks_to_predict: tuple[tuple[int, int], ...] = ()
    frame: Frame = field(default_factory=Frame)

    @property
    def num_steps(self) -> int:
        return self.tracks.num_steps

    @property
    def sdc_xy(self) -> np.ndarray:
        """(T, 2) float64 [m]."""
        return self.tracks.xy[self.sdc_index]

    def validate(self) -> None:
        self.tracks.validate()
        t = self.tracks.num_steps
        _check(self.timestamps_s.shape == (t,), f"Scene.timestamps_s must be ({t},), got {self.timestamps_s.shape}")
        _check(0 <= self.sdc_index < self.tracks.num_objects,
               f"Scene.sdc_index {self.sdc_index} out of range for {self.tracks.num_objects} tracks")
        _check(0 <= self.current_time_index < t, f"Scene.current_time_index {self.current_time_index} out of range")
        _check(bool(self.tracks.valid[self.sdc_index, self.current_time_index]),
               "the SDC must be valid at the current time index")
        self.roadgraph.validate()
        if self.traffic_lights is not None:
            self.traffic_lights.validate(t)
        if self.route is not None:
            self.route.validate()

    def ego_frame(self, time_index: int | None = None) -> Frame:
        """The SDC's frame at `time_index` (default: current), in this scene's coordinates:
        origin at the SDC centre, +x along its heading, +y to its left."""
        t = self.current_time_index if time_index is None else time_index
        _check(bool(self.tracks.valid[self.sdc_index, t]), f"the SDC is not valid at time index {t}")
        return Frame((float(self.tracks.x[self.sdc_index, t]), float(self.tracks.y[self.sdc_index, t])),
                     float(self.tracks.heading[self.sdc_index, t]))

    def in_frame(self, frame: Frame) -> "Scene":
        """This scene with every coordinate expressed in `frame` (given in this scene's coordinates)."""
        return dataclasses.replace(
            self,
            tracks=self.tracks.in_frame(frame),
            roadgraph=self.roadgraph.in_frame(frame),
            traffic_lights=None if self.traffic_lights is None else self.traffic_lights.in_frame(frame),
            route=None if self.route is None else self.route.in_frame(frame),
            frame=self.frame.compose(frame),
        )

    def in_ego_frame(self, time_index: int | None = None) -> "Scene":
        """This scene in the SDC's frame at `time_index` (default: the current time)."""
        return self.in_frame(self.ego_frame(time_index))

    def in_world_frame(self) -> "Scene":
        inv = Frame((0.0, 0.0), 0.0)
        if self.frame == inv:
            return self
        # The world expressed in this scene's frame: inverse of self.frame.
        o = self.frame.rotation.T @ (-np.asarray(self.frame.origin_xy))
        back = Frame((float(o[0]), float(o[1])), -self.frame.yaw)
        out = self.in_frame(back)
        return dataclasses.replace(out, frame=Frame())

    def with_current_time(self, time_index: int) -> "Scene":
        return dataclasses.replace(self, current_time_index=int(time_index))
