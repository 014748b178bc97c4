"""The map: roadgraph features (lanes, road lines, road edges, crosswalks, ...) and traffic-light states."""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from magnified.types.frame import Frame, _check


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
