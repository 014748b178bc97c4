"""The Scene data type every part of the system consumes: tracks, roadgraph, route, frames."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from magnified.types.frame import Frame, _check
from magnified.types.roadgraph import Roadgraph, TrafficLights


class ObjectType(IntEnum):
    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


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
