"""WOMD `Scenario` protos <-> Scene, and Scenario TFRecord shards: writing, streaming, random access."""
from __future__ import annotations

import dataclasses
import functools
import glob as globlib
import operator
import os
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
from google.protobuf.message import DecodeError

from magnified.io.protos import load_messages
from magnified.types.route import build_route
from magnified.types.roadgraph import FeatureKind, MapFeature, Roadgraph, TrafficLights
from magnified.types.scene import Scene, Tracks
from magnified.types.frame import SceneError
from sim.scenes.tfrecord import BadRecords, TFRecordError, index_records, iter_records, read_record, write_records
from magnified.errors import MagnifiedError

PROTO_PATH = Path(__file__).resolve().parent / "protos" / "scenario.proto"
INT32_MAX = 2**31 - 1


class ScenarioDecodeError(MagnifiedError, ValueError):
    """A record's bytes are not a usable WOMD Scenario; the message names where they came from."""


@functools.cache
def messages() -> dict[str, type]:
    """{short name: message class} for the WOMD schema (compiled once per process)."""
    classes = load_messages(str(PROTO_PATH))
    return {name.rsplit(".", 1)[1]: cls for name, cls in classes.items()}


def scenario_class() -> type:
    return messages()["Scenario"]


# ObjectState columns, in the order Tracks arrays are filled.
_STATE_FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
                 "velocity_x", "velocity_y", "valid")
_TRACK_FIELDS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy", "valid")
_get_state = operator.attrgetter(*_STATE_FIELDS)
_get_xyz = operator.attrgetter("x", "y", "z")

# Map-feature oneof case <-> FeatureKind.
_CASE_OF_KIND = {FeatureKind.LANE: "lane", FeatureKind.ROAD_LINE: "road_line",
                 FeatureKind.ROAD_EDGE: "road_edge", FeatureKind.STOP_SIGN: "stop_sign",
                 FeatureKind.CROSSWALK: "crosswalk", FeatureKind.SPEED_BUMP: "speed_bump",
                 FeatureKind.DRIVEWAY: "driveway"}
_KIND_OF_CASE = {case: kind for kind, case in _CASE_OF_KIND.items()}
_POLYGON_KINDS = (FeatureKind.CROSSWALK, FeatureKind.SPEED_BUMP, FeatureKind.DRIVEWAY)


# ----------------------------------------------------------------------------- Scene -> proto


def scene_to_proto(scene: Scene):
    """The WOMD Scenario message of `scene` (written in the world frame; the route is not stored)."""
    m = messages()
    scene = scene.in_world_frame()
    scene.validate()
    tr = scene.tracks
    if tr.num_objects and (tr.ids.min() < -INT32_MAX - 1 or tr.ids.max() > INT32_MAX):
        raise SceneError(f"scene {scene.scenario_id!r}: track ids must fit WOMD's int32")
    msg = m["Scenario"](scenario_id=scene.scenario_id, current_time_index=int(scene.current_time_index),
                        sdc_track_index=int(scene.sdc_index))
    msg.timestamps_seconds.extend(scene.timestamps_s.tolist())
    columns = [getattr(tr, name).tolist() for name in _TRACK_FIELDS]  # each (A, T) nested lists
    for a in range(tr.num_objects):
        add = msg.tracks.add(id=int(tr.ids[a]), object_type=int(tr.object_type[a])).states.add
        for cx, cy, cz, length, width, height, heading, vx, vy, valid in zip(*(col[a] for col in columns)):
            add(center_x=cx, center_y=cy, center_z=cz, length=length, width=width, height=height,
                heading=heading, velocity_x=vx, velocity_y=vy, valid=valid)
    for feature in scene.roadgraph.features:
        try:
            _feature_to_proto(feature, msg.map_features.add(id=int(feature.id)))
        except ValueError as e:
            raise SceneError(f"scene {scene.scenario_id!r}: map feature {feature.id}: {e}") from None
    if scene.traffic_lights is not None:
        _lights_to_proto(scene.traffic_lights, msg)
    msg.objects_of_interest.extend(int(i) for i in scene.objects_of_interest)
    for track_index, difficulty in scene.tracks_to_predict:
        msg.tracks_to_predict.add(track_index=int(track_index), difficulty=int(difficulty))
    return msg


def _add_points(container, points: np.ndarray) -> None:
    """Append (N, 3) points to a repeated MapPoint field (add() builds in place; extend() would copy)."""
    add = container.add
    for x, y, z in points.tolist():
        add(x=x, y=y, z=z)


def _feature_to_proto(f: MapFeature, mf) -> None:
    data = getattr(mf, _CASE_OF_KIND[FeatureKind(f.kind)])
    data.SetInParent()  # selects the oneof case even when every field is empty
    if f.kind == FeatureKind.LANE:
        data.speed_limit_mph = float(f.speed_limit_mph)
        data.type = int(f.subtype)
        data.interpolating = bool(f.interpolating)
        _add_points(data.polyline, f.points)
        data.entry_lanes.extend(int(i) for i in f.entry_lanes)
        data.exit_lanes.extend(int(i) for i in f.exit_lanes)
        for lane_id in f.left_neighbors:
            data.left_neighbors.add(feature_id=int(lane_id))
        for lane_id in f.right_neighbors:
            data.right_neighbors.add(feature_id=int(lane_id))
    elif f.kind in (FeatureKind.ROAD_LINE, FeatureKind.ROAD_EDGE):
        data.type = int(f.subtype)
        _add_points(data.polyline, f.points)
    elif f.kind == FeatureKind.STOP_SIGN:
        if len(f.points) > 1:
            raise ValueError(f"a stop sign has one position, got {len(f.points)} points")
        data.lane.extend(int(i) for i in f.controlled_lanes)
        if len(f.points):
            x, y, z = f.points[0].tolist()
            data.position.x, data.position.y, data.position.z = x, y, z
    else:  # crosswalk, speed bump, driveway
        _add_points(data.polygon, f.points)


def _lights_to_proto(lights: TrafficLights, msg) -> None:
    """One DynamicMapState per time step holding its valid lane states in slot order."""
    lane_id, state, stop_xy, valid = (lights.lane_id.tolist(), lights.state.tolist(),
                                      lights.stop_xy.tolist(), lights.valid.tolist())
    for t in range(len(valid)):
        step = msg.dynamic_map_states.add()
        for slot, ok in enumerate(valid[t]):
            if ok:
                x, y = stop_xy[t][slot]
                ls = step.lane_states.add(lane=lane_id[t][slot], state=state[t][slot])
                ls.stop_point.x, ls.stop_point.y, ls.stop_point.z = x, y, 0.0


# ----------------------------------------------------------------------------- proto -> Scene


def proto_to_scene(msg) -> Scene:
    """The Scene (world frame, route built) of a Scenario message; SceneError if it is unusable."""
    num_steps = len(msg.timestamps_seconds)
    if len(msg.tracks) == 0:
        raise SceneError("the Scenario has no tracks")
    rows: list[tuple] = []
    for a, track in enumerate(msg.tracks):
        if len(track.states) != num_steps:
            raise SceneError(f"track {a} (id {track.id}) has {len(track.states)} states "
                             f"but the Scenario has {num_steps} timestamps")
        rows.extend(map(_get_state, track.states))
    num_tracks = len(msg.tracks)
    table = np.array(rows, np.float64).reshape(num_tracks, num_steps, len(_STATE_FIELDS))  # (A, T, 10)
    cols = {name: table[..., i] for i, name in enumerate(_TRACK_FIELDS)}
    tracks = Tracks(
        x=cols["x"].copy(), y=cols["y"].copy(), z=cols["z"].copy(),
        heading=cols["heading"].astype(np.float32), vx=cols["vx"].astype(np.float32),
        vy=cols["vy"].astype(np.float32), length=cols["length"].astype(np.float32),
        width=cols["width"].astype(np.float32), height=cols["height"].astype(np.float32),
        valid=cols["valid"] != 0,
        object_type=np.array([t.object_type for t in msg.tracks], np.int8),
        ids=np.array([t.id for t in msg.tracks], np.int64),
    )
    features = tuple(f for f in map(_feature_from_proto, msg.map_features) if f is not None)
    scene = Scene(
        scenario_id=msg.scenario_id,
        timestamps_s=np.array(msg.timestamps_seconds, np.float64),
        current_time_index=int(msg.current_time_index),
        sdc_index=int(msg.sdc_track_index),
        tracks=tracks,
        roadgraph=Roadgraph(features),
        traffic_lights=_lights_from_proto(msg.dynamic_map_states, num_steps),
        objects_of_interest=tuple(int(i) for i in msg.objects_of_interest),
        tracks_to_predict=tuple((int(p.track_index), int(p.difficulty)) for p in msg.tracks_to_predict),
    )
    scene.validate()
    return dataclasses.replace(scene, route=build_route(scene))


def _points_from_proto(points) -> np.ndarray:
    return np.array(list(map(_get_xyz, points)), np.float64).reshape(-1, 3)  # (N, 3)


def _feature_from_proto(mf) -> MapFeature | None:
    """A MapFeature, or None for a feature with no data (nothing to draw or query)."""
    case = mf.WhichOneof("feature_data")
    if case is None:
        return None
    kind = _KIND_OF_CASE[case]
    data = getattr(mf, case)
    fid = int(mf.id)
    if kind == FeatureKind.LANE:
        return MapFeature(
            id=fid, kind=kind, points=_points_from_proto(data.polyline), subtype=int(data.type),
            entry_lanes=tuple(data.entry_lanes), exit_lanes=tuple(data.exit_lanes),
            left_neighbors=tuple(n.feature_id for n in data.left_neighbors),
            right_neighbors=tuple(n.feature_id for n in data.right_neighbors),
            speed_limit_mph=float(data.speed_limit_mph), interpolating=bool(data.interpolating))
    if kind in (FeatureKind.ROAD_LINE, FeatureKind.ROAD_EDGE):
        return MapFeature(id=fid, kind=kind, points=_points_from_proto(data.polyline), subtype=int(data.type))
    if kind == FeatureKind.STOP_SIGN:
        points = _points_from_proto([data.position]) if data.HasField("position") else np.zeros((0, 3))
        return MapFeature(id=fid, kind=kind, points=points, controlled_lanes=tuple(data.lane))
    return MapFeature(id=fid, kind=kind, points=_points_from_proto(data.polygon))


def _lights_from_proto(states, num_steps: int) -> TrafficLights | None:
    """(T, L) slots, one per (lane id, repeat within a step) in order of first appearance.

    So a slot keeps one lane over time; at steps where its lane has no state the slot is invalid
    (state 0, stop point 0, lane id still the slot's lane). None when the file has no signal states.
    """
    if len(states) == 0:
        return None
    if len(states) > num_steps:
        raise SceneError(f"the Scenario has {len(states)} dynamic map states for {num_steps} timestamps")
    slots: dict[tuple[int, int], int] = {}
    entries = []  # (t, slot, state, x, y)
    for t, step in enumerate(states):
        seen: dict[int, int] = {}
        for ls in step.lane_states:
            repeat = seen.get(ls.lane, 0)
            seen[ls.lane] = repeat + 1
            slot = slots.setdefault((ls.lane, repeat), len(slots))
            entries.append((t, slot, ls.state, ls.stop_point.x, ls.stop_point.y))
    num_slots = len(slots)
    lane_id = np.zeros((num_steps, num_slots), np.int64)
    lane_id[:] = np.array([lane for lane, _ in slots], np.int64)
    state = np.zeros((num_steps, num_slots), np.int8)
    stop_xy = np.zeros((num_steps, num_slots, 2), np.float64)
    valid = np.zeros((num_steps, num_slots), bool)
    if entries:
        t, slot, st, x, y = (np.array(c) for c in zip(*entries))
        state[t, slot] = st
        stop_xy[t, slot, 0], stop_xy[t, slot, 1] = x, y
        valid[t, slot] = True
    return TrafficLights(lane_id=lane_id, state=state, stop_xy=stop_xy, valid=valid)


# ----------------------------------------------------------------------------- bytes


def encode_scene(scene: Scene) -> bytes:
    """The serialised WOMD Scenario of `scene`."""
    return scene_to_proto(scene).SerializeToString()


def decode_scene(data: bytes, where: str = "") -> Scene:
    """The Scene of serialised Scenario bytes; ScenarioDecodeError (naming `where`) if they are not one."""
    msg = scenario_class()()
    prefix = f"{where}: " if where else ""
    try:
        msg.ParseFromString(data)
    except DecodeError as e:
        raise ScenarioDecodeError(f"{prefix}not a WOMD Scenario protobuf ({e})") from None
    try:
        return proto_to_scene(msg)
    except (SceneError, ValueError, IndexError) as e:
        raise ScenarioDecodeError(f"{prefix}not a usable WOMD Scenario: {e}") from None


# ----------------------------------------------------------------------------- files


def resolve_paths(spec: str | os.PathLike | Iterable[str | os.PathLike]) -> list[Path]:
    """Sorted files named by a glob, a directory (its non-hidden files), a file, or a list of those."""
    items = [spec] if isinstance(spec, (str, os.PathLike)) else list(spec)
    found: set[Path] = set()
    for item in items:
        p = Path(item)
        if p.is_dir():
            files = [c for c in p.iterdir() if c.is_file() and not c.name.startswith(".")]
            if not files:
                raise FileNotFoundError(f"scene directory {str(p)!r} holds no files")
        elif p.is_file():
            files = [p]
        else:
            files = [Path(m) for m in globlib.glob(str(item)) if Path(m).is_file()]
            if not files:
                raise FileNotFoundError(f"no scene files match {str(item)!r}")
        found.update(files)
    if not found:
        raise FileNotFoundError("no scene files given")
    return sorted(found)


class NoScenesKept(MagnifiedError, ValueError):
    """Skipping bad records left no scene at all."""


def check_kept(kept: int, bad: BadRecords, paths: Sequence[Path]) -> None:
    """NoScenesKept when skipping bad records left no scene at all (not a TFRecord file, or all corrupt)."""
    if kept == 0:
        first = f"; the first: {bad.messages[0]}" if bad.messages else ""
        raise NoScenesKept(f"--skip-bad kept 0 scenes of {', '.join(map(str, paths))}: {bad.count} bad records "
                            f"skipped{first}")


def write_scenes(path: str | os.PathLike, scenes: Iterable[Scene]) -> list[int]:
    """Write scenes as one Scenario TFRecord shard (atomically); returns each record's byte offset."""
    return write_records(path, (encode_scene(s) for s in scenes))


def iter_scenes(spec, skip_bad: bool = False, bad: BadRecords | None = None) -> Iterator[Scene]:
    """Stream the scenes of every shard named by `spec` (see resolve_paths), shard by shard in order.

    With skip_bad, corrupt records and records that are not Scenarios are counted in `bad` and skipped.
    """
    bad = bad if bad is not None else BadRecords()
    for path in resolve_paths(spec):
        for offset, data in iter_records(path, skip_bad=skip_bad, bad=bad):
            try:
                yield decode_scene(data, where=f"{path}: record at byte offset {offset}")
            except ScenarioDecodeError as e:
                if not skip_bad:
                    raise
                bad.add(e)


class SceneDataset:
    """Random access to the scenes of a set of shards, through a record-offset index.

    The index is built once (record headers only; with skip_bad, every data CRC is checked and bad
    records are left out and counted in `.bad`). Each read opens and closes its file, so the
    dataset holds no file handles and works as-is in forked or spawned worker processes.
    """

    def __init__(self, spec: str | os.PathLike | Sequence[str | os.PathLike], skip_bad: bool = False):
        self.paths: list[Path] = resolve_paths(spec)
        self.skip_bad = skip_bad
        self.bad = BadRecords()
        per_file = [index_records(p, verify_data=skip_bad, skip_bad=skip_bad, bad=self.bad) for p in self.paths]
        self._file = np.concatenate([np.full(len(o), i, np.int32) for i, o in enumerate(per_file)])  # (N,)
        self._offset = np.concatenate(per_file) if per_file else np.zeros(0, np.int64)  # (N,)
        if skip_bad:
            check_kept(len(self), self.bad, self.paths)

    def __len__(self) -> int:
        return int(len(self._offset))

    def record(self, index: int) -> tuple[Path, int]:
        """(file, byte offset) of scene `index` (negative counts from the end)."""
        n = len(self)
        i = operator.index(index)
        if not -n <= i < n:
            raise IndexError(f"scene index {index} out of range for {n} scenes")
        i %= n
        return self.paths[int(self._file[i])], int(self._offset[i])

    def __getitem__(self, index: int) -> Scene:
        path, offset = self.record(index)
        data = read_record(path, offset)
        return decode_scene(data, where=f"{path}: record at byte offset {offset}")

    def __iter__(self) -> Iterator[Scene]:
        return (self[i] for i in range(len(self)))


__all__ = ["BadRecords", "PROTO_PATH", "SceneDataset", "ScenarioDecodeError", "TFRecordError",
           "decode_scene", "encode_scene", "iter_scenes", "messages", "proto_to_scene", "resolve_paths",
           "scenario_class", "scene_to_proto", "write_scenes"]
