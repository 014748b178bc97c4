"""WOMD Scenario reader/writer: exact round trips, hand-encoded wire bytes, bad input, random access."""
from __future__ import annotations

import dataclasses
import multiprocessing
import struct

import numpy as np
import pytest

from magnified.types.route import build_route
from magnified.types.roadgraph import FeatureKind, MapFeature, Roadgraph, TrafficLights
from magnified.types.frame import Frame, SceneError
from magnified.types.scene import Scene, Tracks
from sim.scenes.tfrecord import TFRecordError, write_records
from sim.scenes.womd import (BadRecords, SceneDataset, ScenarioDecodeError, decode_scene, encode_scene,
                      iter_scenes, messages, resolve_paths, scene_to_proto, write_scenes)


# ----------------------------------------------------------------------------- random scene builder


def _poly(rng, n: int) -> np.ndarray:
    return rng.normal(0, 30, (n, 3))  # (n, 3) float64 [m]


def random_scene(rng: np.random.Generator, num_tracks: int = 6, num_steps: int = 91,
                 scenario_id: str = "scene", num_lanes: int = 4, num_lights: int = 3) -> Scene:
    """A scene with every Scene field set to random values in the dtypes of magnified/types/scene.py."""
    a, t = num_tracks, num_steps
    current = min(10, t - 1)
    f32 = lambda lo, hi: rng.uniform(lo, hi, (a, t)).astype(np.float32)  # noqa: E731
    valid = rng.random((a, t)) < 0.8
    sdc = int(rng.integers(a))
    valid[sdc, current] = True
    tracks = Tracks(
        x=rng.normal(1000, 50, (a, t)), y=rng.normal(-2000, 50, (a, t)), z=rng.normal(5, 1, (a, t)),
        heading=f32(-np.pi, np.pi), vx=f32(-20, 20), vy=f32(-20, 20),
        length=f32(0.5, 12), width=f32(0.5, 3), height=f32(0.5, 4), valid=valid,
        object_type=rng.integers(0, 5, a).astype(np.int8),
        ids=rng.choice(2**31 - 1, a, replace=False).astype(np.int64),
    )
    lane_ids = [100 + i for i in range(num_lanes)]
    pick = lambda k: tuple(int(i) for i in rng.choice(lane_ids, k, replace=False))  # noqa: E731
    features = []
    for i in lane_ids:
        features.append(MapFeature(
            id=i, kind=FeatureKind.LANE, points=_poly(rng, int(rng.integers(2, 30))),
            subtype=int(rng.integers(0, 4)), entry_lanes=pick(2), exit_lanes=pick(1),
            left_neighbors=pick(1), right_neighbors=pick(2), speed_limit_mph=float(rng.uniform(10, 70)),
            interpolating=bool(rng.integers(2))))
    features += [MapFeature(id=200 + i, kind=FeatureKind.ROAD_LINE, points=_poly(rng, 5), subtype=i)
                 for i in range(9)]
    features += [MapFeature(id=300 + i, kind=FeatureKind.ROAD_EDGE, points=_poly(rng, 7), subtype=i)
                 for i in range(3)]
    features += [
        MapFeature(id=400, kind=FeatureKind.STOP_SIGN, points=_poly(rng, 1), controlled_lanes=pick(2)),
        MapFeature(id=401, kind=FeatureKind.STOP_SIGN, points=np.zeros((0, 3)), controlled_lanes=()),
        MapFeature(id=500, kind=FeatureKind.CROSSWALK, points=_poly(rng, 4)),
        MapFeature(id=600, kind=FeatureKind.SPEED_BUMP, points=_poly(rng, 4)),
        MapFeature(id=700, kind=FeatureKind.DRIVEWAY, points=_poly(rng, 5)),
        MapFeature(id=-5, kind=FeatureKind.LANE, points=np.zeros((0, 3))),  # empty lane, negative id
    ]
    # Traffic lights in the reader's slot form: one lane per slot, slots in order of first appearance.
    light_valid = rng.random((t, num_lights)) < 0.7
    light_valid[0] = True
    light_lane = np.tile(np.array(lane_ids[:num_lights], np.int64), (t, 1))
    lights = TrafficLights(
        lane_id=light_lane,
        state=np.where(light_valid, rng.integers(0, 9, (t, num_lights)), 0).astype(np.int8),
        stop_xy=np.where(light_valid[..., None], rng.normal(0, 40, (t, num_lights, 2)), 0.0),
        valid=light_valid)
    return Scene(
        scenario_id=scenario_id, timestamps_s=np.arange(t) * 0.1 + rng.uniform(0, 1),
        current_time_index=current, sdc_index=sdc, tracks=tracks, roadgraph=Roadgraph(tuple(features)),
        traffic_lights=lights,
        objects_of_interest=tuple(int(i) for i in tracks.ids[:2]),
        tracks_to_predict=tuple((int(i), int(rng.integers(0, 3))) for i in range(min(3, a))))


def assert_same(expected, actual, where: str = "scene") -> None:
    """Exact equality of dataclasses, arrays (values and dtype), tuples and scalars, recursively."""
    if dataclasses.is_dataclass(expected):
        assert type(expected) is type(actual), where
        for f in dataclasses.fields(expected):
            assert_same(getattr(expected, f.name), getattr(actual, f.name), f"{where}.{f.name}")
    elif isinstance(expected, np.ndarray):
        assert isinstance(actual, np.ndarray), where
        assert actual.dtype == expected.dtype, f"{where}: dtype {actual.dtype} != {expected.dtype}"
        assert actual.shape == expected.shape, f"{where}: shape {actual.shape} != {expected.shape}"
        assert np.array_equal(actual, expected), f"{where}: values differ"
    elif isinstance(expected, (tuple, list)):
        assert isinstance(actual, type(expected)) and len(actual) == len(expected), where
        for i, (e, a) in enumerate(zip(expected, actual)):
            assert_same(e, a, f"{where}[{i}]")
    else:
        assert type(actual) is type(expected) and actual == expected, f"{where}: {actual!r} != {expected!r}"


def expected_after_read(scene: Scene) -> Scene:
    """What the reader gives back: the same scene with its route built."""
    return dataclasses.replace(scene, route=build_route(scene))


# ----------------------------------------------------------------------------- round trips


def test_round_trip_keeps_every_field_exactly():
    rng = np.random.default_rng(0)
    scene = random_scene(rng)
    back = decode_scene(encode_scene(scene))
    assert back.route is not None and back.route.valid.any()
    assert_same(expected_after_read(scene), back)


def test_round_trip_without_traffic_lights_and_with_empty_ones():
    rng = np.random.default_rng(1)
    base = random_scene(rng, num_tracks=2, num_steps=11)
    no_lights = dataclasses.replace(base, traffic_lights=None)
    empty = dataclasses.replace(base, traffic_lights=TrafficLights.empty(11))
    assert_same(expected_after_read(no_lights), decode_scene(encode_scene(no_lights)))
    assert_same(expected_after_read(empty), decode_scene(encode_scene(empty)))


def test_files_round_trip_stream_and_random_access(tmp_path):
    rng = np.random.default_rng(2)
    scenes = [random_scene(rng, num_tracks=3, scenario_id=f"s{i}") for i in range(5)]
    write_scenes(tmp_path / "b.tfrecord-00001-of-00002", scenes[3:])
    write_scenes(tmp_path / "b.tfrecord-00000-of-00002", scenes[:3])
    streamed = list(iter_scenes(str(tmp_path / "b.tfrecord-*")))
    assert [s.scenario_id for s in streamed] == [f"s{i}" for i in range(5)]  # shards in sorted order
    for s, back in zip(scenes, streamed):
        assert_same(expected_after_read(s), back)
    ds = SceneDataset(tmp_path)  # a directory means all its files
    assert len(ds) == 5 and ds.paths == sorted(tmp_path.iterdir())
    assert [ds[i].scenario_id for i in (4, 0, 2, -1)] == ["s4", "s0", "s2", "s4"]
    assert_same(expected_after_read(scenes[3]), ds[3])
    path, offset = ds.record(4)
    assert path.name.endswith("00001-of-00002") and offset > 0
    with pytest.raises(IndexError, match="out of range"):
        ds[5]
    single = SceneDataset(tmp_path / "b.tfrecord-00001-of-00002")
    assert len(single) == 2 and single[0].scenario_id == "s3"


def test_scene_in_another_frame_is_written_in_world_frame():
    rng = np.random.default_rng(3)
    scene = random_scene(rng, num_tracks=3, num_steps=20)
    back = decode_scene(encode_scene(scene.in_ego_frame()))
    assert back.frame == Frame()
    np.testing.assert_allclose(back.tracks.x, scene.tracks.x, atol=1e-6)
    np.testing.assert_allclose(back.roadgraph.features[0].points, scene.roadgraph.features[0].points, atol=1e-6)


def test_writer_rejects_ids_outside_int32():
    scene = random_scene(np.random.default_rng(4), num_tracks=2, num_steps=11)
    big = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, ids=np.array([1, 2**40])))
    with pytest.raises(SceneError, match="int32"):
        scene_to_proto(big)


# ----------------------------------------------------------------------------- hand-encoded wire bytes


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1  # negative int64 -> two's complement, 10 bytes
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
    return _varint(field << 3 | wire_type)


def _vint(field: int, v: int) -> bytes:
    return _key(field, 0) + _varint(v)


def _f64(field: int, v: float) -> bytes:
    return _key(field, 1) + struct.pack("<d", v)


def _f32(field: int, v: float) -> bytes:
    return _key(field, 5) + struct.pack("<f", v)


def _ld(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _varint(len(payload)) + payload


def test_hand_encoded_scenario_with_packed_unpacked_and_unknown_fields():
    times = [0.0, 0.1, 0.2]

    def state(x: float, valid: bool) -> bytes:
        return (_f64(2, x) + _f64(3, -x) + _f64(4, 1.5) + _f32(5, 4.5) + _f32(6, 2.0) + _f32(7, 1.25)
                + _f32(8, 0.5) + _f32(9, 3.0) + _f32(10, -1.0) + _vint(11, int(valid))
                + _vint(77, 12345))  # unknown varint field inside ObjectState

    track0 = _vint(1, 42) + _vint(2, 1) + b"".join(_ld(3, state(10.0 + i, True)) for i in range(3))
    track1 = (_vint(1, 7) + _vint(2, 2) + _ld(3, state(0.0, False)) + _ld(3, state(1.0, True))
              + _ld(3, state(2.0, True)) + _f32(99, 9.0))  # unknown fixed32 field inside Track
    point = lambda x, y: _f64(1, x) + _f64(2, y) + _f64(3, 0.25)  # noqa: E731
    lane = (_f64(1, 25.0) + _vint(2, 2) + _vint(3, 1) + _ld(8, point(0.0, 0.0)) + _ld(8, point(10.0, 0.0))
            + _vint(9, 5) + _vint(9, 6)  # entry_lanes UNPACKED (our schema declares them packed)
            + _ld(10, _varint(8) + _varint(-3))  # exit_lanes packed, with a negative int64
            + _ld(11, _vint(1, 5) + _vint(2, 0) + _vint(3, 1)))  # a left neighbour with its indices
    edge = _vint(1, 1) + _ld(2, point(0.0, -2.0)) + _ld(2, point(10.0, -2.0))
    lane_state = _vint(1, 9) + _vint(2, 4) + _ld(3, point(10.0, 0.0))
    data = b"".join([
        _ld(5, b"hand-made"),
        b"".join(_f64(1, t) for t in times),  # timestamps UNPACKED (proto2 default, as real files)
        _ld(2, track0), _ld(2, track1),
        _ld(8, _vint(1, 9) + _ld(3, lane)),
        _ld(8, _vint(1, 11) + _ld(5, edge)),
        _ld(7, _ld(1, lane_state)), _ld(7, b""), _ld(7, _ld(1, lane_state)),
        _vint(6, 0), _vint(10, 1),
        _ld(4, _varint(42) + _varint(7)),  # objects_of_interest PACKED (our schema: unpacked)
        _ld(11, _vint(1, 1) + _vint(2, 2)),
        _ld(12, b"\x0a\x03abc"),  # unknown field 12 (real WOMD: compressed laser data)
        _vint(1000, 1), _f64(2047, 3.5),  # unknown top-level varint and fixed64 fields
    ])
    scene = decode_scene(data, where="hand")
    assert scene.scenario_id == "hand-made"
    assert_same(np.array(times), scene.timestamps_s)
    assert scene.current_time_index == 1 and scene.sdc_index == 0
    assert_same(np.array([42, 7], np.int64), scene.tracks.ids)
    assert_same(np.array([1, 2], np.int8), scene.tracks.object_type)
    assert_same(np.array([[10.0, 11.0, 12.0], [0.0, 1.0, 2.0]]), scene.tracks.x)
    assert_same(-scene.tracks.x, scene.tracks.y)
    assert_same(np.full((2, 3), 1.5), scene.tracks.z)
    assert_same(np.full((2, 3), 4.5, np.float32), scene.tracks.length)
    assert_same(np.full((2, 3), 1.25, np.float32), scene.tracks.height)
    assert_same(np.full((2, 3), -1.0, np.float32), scene.tracks.vy)
    assert_same(np.array([[True] * 3, [False, True, True]]), scene.tracks.valid)
    lane_f, edge_f = scene.roadgraph.features
    assert lane_f.kind == FeatureKind.LANE and lane_f.id == 9 and lane_f.subtype == 2
    assert lane_f.entry_lanes == (5, 6) and lane_f.exit_lanes == (8, -3) and lane_f.left_neighbors == (5,)
    assert lane_f.speed_limit_mph == 25.0 and lane_f.interpolating is True
    assert_same(np.array([[0.0, 0.0, 0.25], [10.0, 0.0, 0.25]]), lane_f.points)
    assert edge_f.kind == FeatureKind.ROAD_EDGE and edge_f.subtype == 1 and len(edge_f.points) == 2
    assert scene.objects_of_interest == (42, 7) and scene.tracks_to_predict == ((1, 2),)
    lights = scene.traffic_lights
    assert_same(np.array([[True], [False], [True]]), lights.valid)
    assert_same(np.array([[4], [0], [4]], np.int8), lights.state)
    assert_same(np.full((3, 1), 9, np.int64), lights.lane_id)
    assert scene.route is not None and scene.route.valid.all()


def test_writer_uses_real_womd_packing():
    m = messages()
    lane = m["LaneCenter"](entry_lanes=[1, 2])
    assert lane.SerializeToString() == _ld(9, b"\x01\x02")  # packed, as in map.proto
    scenario = m["Scenario"](timestamps_seconds=[0.5], objects_of_interest=[3])
    assert scenario.SerializeToString() == _f64(1, 0.5) + _vint(4, 3)  # unpacked proto2 defaults


def test_traffic_light_slots_follow_lanes_over_time():
    m = messages()
    msg = m["Scenario"](timestamps_seconds=[0.0, 0.1, 0.2])
    msg.tracks.add(id=1).states.extend([m["ObjectState"](valid=True)] * 3)
    for lanes in ([5], [7, 5], [7]):
        step = msg.dynamic_map_states.add()
        for lane in lanes:
            step.lane_states.add(lane=lane, state=lane % 9, stop_point=m["MapPoint"](x=lane, y=1))
    scene = decode_scene(msg.SerializeToString())
    lights = scene.traffic_lights
    assert_same(np.array([[5, 7]] * 3, np.int64), lights.lane_id)
    assert_same(np.array([[True, False], [True, True], [False, True]]), lights.valid)
    assert_same(np.array([[5, 0], [5, 7], [0, 7]], np.int8), lights.state)
    assert lights.stop_xy[1, 1].tolist() == [7.0, 1.0]


# ----------------------------------------------------------------------------- bad input


def test_non_scenario_payloads_name_where():
    with pytest.raises(ScenarioDecodeError, match="shard-7 @ 96.*not a WOMD Scenario protobuf"):
        decode_scene(b"\xff\xff\xff\xff", where="shard-7 @ 96")
    with pytest.raises(ScenarioDecodeError, match="here.*no tracks"):
        decode_scene(b"", where="here")


def test_bad_record_in_shard_names_file_and_offset_and_skip_mode_counts(tmp_path):
    rng = np.random.default_rng(5)
    good = [encode_scene(random_scene(rng, num_tracks=2, num_steps=11, scenario_id=f"g{i}")) for i in range(3)]
    path = tmp_path / "mixed.tfrecord"
    offsets = write_records(path, [good[0], b"\x08\x01not a scenario", good[1], good[2]])
    with pytest.raises(ScenarioDecodeError, match=f"mixed.tfrecord: record at byte offset {offsets[1]}"):
        list(iter_scenes(path))
    bad = BadRecords()
    assert [s.scenario_id for s in iter_scenes(path, skip_bad=True, bad=bad)] == ["g0", "g1", "g2"]
    assert bad.count == 1
    # Corrupt the data of record 1: CRC error in streaming and random access; skip mode drops it.
    path = tmp_path / "crc.tfrecord"
    offsets = write_records(path, good)
    raw = bytearray(path.read_bytes())
    raw[offsets[1] + 20] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(TFRecordError, match=f"crc.tfrecord: record at byte offset {offsets[1]}: bad data CRC"):
        list(iter_scenes(path))
    ds = SceneDataset(path)
    assert ds[0].scenario_id == "g0"
    with pytest.raises(TFRecordError, match=f"offset {offsets[1]}"):
        ds[1]
    skipping = SceneDataset(path, skip_bad=True)
    assert len(skipping) == 2 and skipping.bad.count == 1
    assert [s.scenario_id for s in skipping] == ["g0", "g2"]


def test_paths_errors():
    with pytest.raises(FileNotFoundError, match="no scene files match '/nonexistent/x-\\*'"):
        resolve_paths("/nonexistent/x-*")
    with pytest.raises(FileNotFoundError, match="no scene files match"):
        SceneDataset("/nonexistent/dir/")


# ----------------------------------------------------------------------------- worker processes


def _read_ids(ds: SceneDataset, indices: list[int]) -> list[str]:
    return [ds[i].scenario_id for i in indices]


def _len_and_ids(ds: SceneDataset, indices: list[int]) -> tuple[int, list[str]]:
    return len(ds), _read_ids(ds, indices)


def test_dataset_works_after_fork_and_pickles(tmp_path):
    rng = np.random.default_rng(6)
    write_scenes(tmp_path / "s.tfrecord", [random_scene(rng, num_tracks=2, num_steps=11, scenario_id=f"p{i}")
                                          for i in range(4)])
    ds = SceneDataset(tmp_path / "s.tfrecord")
    assert ds[1].scenario_id == "p1"  # read in the parent before forking
    with multiprocessing.get_context("fork").Pool(2) as pool:
        got = pool.starmap(_read_ids, [(ds, [3, 0]), (ds, [2, 1])])
    assert got == [["p3", "p0"], ["p2", "p1"]]
    # A spawned worker receives the dataset the way multiprocessing sends it to a fresh interpreter.
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        got = pool.starmap(_len_and_ids, [(ds, [3])])
    assert got == [(4, ["p3"])]
