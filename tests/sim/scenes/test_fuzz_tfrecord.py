"""Fuzzing the TFRecord and Scenario readers with Hypothesis: mutated real shards give a clear error or a valid prefix.

The documented errors are TFRecordError (framing, naming the file and the record's byte offset) and
ScenarioDecodeError (a record that is not a usable Scenario, naming the file and offset). Anything else, a hang
or a huge allocation from a declared length is a bug.
"""
from __future__ import annotations

import functools
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim.scenes.synthetic.generate import generate_scenes
from sim.scenes.tfrecord import BadRecords, TFRecordError, iter_records, masked_crc32c, write_records
from sim.scenes.womd import NoScenesKept, SceneDataset, ScenarioDecodeError, encode_scene, iter_scenes
from tests.fuzzing import mutated
from tests.sim.scenes.test_womd import random_scene

FUZZ = settings(max_examples=120, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
HUGE_LENGTHS = (2**32, 2**40, 2**63 - 1, 2**64 - 1)


@functools.cache
def clean_shard() -> tuple[bytes, tuple[bytes, ...], tuple[int, ...]]:
    """(file bytes, record payloads, record offsets) of a real 3-scene synthetic shard."""
    import tempfile
    from pathlib import Path

    records = tuple(encode_scene(s) for s in generate_scenes(3, seed=0))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "clean.tfrecord"
        offsets = tuple(write_records(path, records))
        return path.read_bytes(), records, offsets


@st.composite
def huge_length(draw) -> bytes:
    """The clean shard with one record's length field set huge, its length CRC fixed up or not."""
    data, _, offsets = clean_shard()
    offset = draw(st.sampled_from(offsets))
    length = draw(st.sampled_from(HUGE_LENGTHS) | st.integers(0, 2**64 - 1))
    header = struct.pack("<Q", length)
    if draw(st.booleans()):  # a consistent header, so only the size check stands between it and a huge read
        header += struct.pack("<I", masked_crc32c(header))
    return data[:offset] + header + data[offset + len(header):]


def damaged_shards() -> st.SearchStrategy[bytes]:
    return mutated(clean_shard()[0]) | huge_length()


def _check_error(e: Exception, path, size: int) -> None:
    assert isinstance(e, TFRecordError), f"undocumented {type(e).__name__}: {e}"
    assert str(path) in str(e) and f"byte offset {e.offset}" in str(e)
    assert 0 <= e.offset <= size


def _is_prefix(got: list[bytes], records: tuple[bytes, ...]) -> bool:
    return list(records[:len(got)]) == got


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.deferred(damaged_shards))
def test_iter_records_gives_a_named_error_or_a_valid_prefix(tmp_path_factory, data):
    _, records, _ = clean_shard()
    path = tmp_path_factory.mktemp("tfr") / "damaged.tfrecord"
    path.write_bytes(data)
    got = []
    try:
        got.extend(d for _, d in iter_records(path))
    except Exception as e:  # noqa: BLE001 - the property is about which exceptions escape
        _check_error(e, path, len(data))
    assert _is_prefix(got, records)
    bad = BadRecords()
    skipped = [d for _, d in iter_records(path, skip_bad=True, bad=bad)]  # never raises
    assert skipped[:len(got)] == got, "skip mode keeps at least the strict reader's valid prefix"
    assert all(d in records for d in skipped)
    assert all(str(path) in m for m in bad.messages)


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.deferred(damaged_shards))
def test_scene_dataset_gives_a_named_error_or_the_good_scenes(tmp_path_factory, data):
    _, records, _ = clean_shard()
    ids = {s.scenario_id for s in generate_scenes(3, seed=0)}
    path = tmp_path_factory.mktemp("ds") / "damaged.tfrecord"
    path.write_bytes(data)
    try:
        ds = SceneDataset(path)
        for i in range(len(ds)):
            assert ds[i].scenario_id in ids
    except Exception as e:  # noqa: BLE001
        _check_error(e, path, len(data))
    try:
        skipping = SceneDataset(path, skip_bad=True)  # checks every data CRC up front
    except NoScenesKept as e:  # only when it kept no scene at all
        assert "kept 0 scenes" in str(e) and str(path) in str(e)
        return
    assert len(skipping) >= 1 and {s.scenario_id for s in skipping} <= ids


@functools.cache
def small_scenario() -> bytes:
    """A Scenario record of 11 steps and 3 tracks (so each example decodes fast)."""
    import numpy as np

    from sim.scenes.womd import decode_scene

    data = encode_scene(random_scene(np.random.default_rng(0), num_tracks=3, num_steps=11, scenario_id="small"))
    decode_scene(data)  # the control: unmutated, it decodes
    return data


@pytest.mark.timeout(120)
@FUZZ
@given(payload=st.deferred(lambda: mutated(small_scenario())))
def test_mutated_scenarios_in_good_frames_decode_or_raise_scenario_decode_error(tmp_path_factory, payload):
    path = tmp_path_factory.mktemp("sc") / "scenarios.tfrecord"
    offsets = write_records(path, [small_scenario(), payload])  # valid framing around a damaged Scenario
    try:
        scenes = list(iter_scenes(path))
        assert len(scenes) == 2
    except ScenarioDecodeError as e:
        assert f"{path}: record at byte offset {offsets[1]}" in str(e)
    bad = BadRecords()
    assert len(list(iter_scenes(path, skip_bad=True, bad=bad))) + bad.count == 2
    ds = SceneDataset(path)
    try:
        ds[1]
    except ScenarioDecodeError as e:
        assert f"record at byte offset {offsets[1]}" in str(e)
