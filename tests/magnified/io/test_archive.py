"""MCAP archive on real files: round trip, rotation, crash recovery, disk full, Foxglove channels, the info CLI."""
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.stream_reader import StreamReader

from magnified.io.archive import (BEV_TOPIC, PLAN_TOPIC, ROLLOUTS_TOPIC, ArchiveError, ArchiveWriter, archive_files, iter_archive, summarize)
from magnified.io.foxglove import classes_from_schema
from magnified.io.rollout_example import example_rollout

ROOT = Path(__file__).resolve().parents[3]
CONFIG = {"rl": {"alpha": 0.1}, "transport": {"run": "demo"}}


def _rollouts(n, start=0):
    return [example_rollout(i, actor_id=f"actor-{i % 2}", policy_version=i // 4, num_agents=3)
            for i in range(start, start + n)]


def _write(run_dir, rollouts, **kw):
    with ArchiveWriter(run_dir, CONFIG, run="demo", **kw) as w:
        for i in range(0, len(rollouts), 5):
            w.write(rollouts[i:i + 5])
    return w


def test_round_trip_and_rotation(tmp_path):
    rollouts = _rollouts(60)
    w = _write(tmp_path, rollouts, max_bytes=40_000)
    files = archive_files(tmp_path)
    assert len(files) >= 2 and files == w.files
    assert [f.name for f in files][:2] == ["rollouts-0000.mcap", "rollouts-0001.mcap"]
    assert not list((tmp_path / "rollouts").glob("*.part"))
    back = list(iter_archive(tmp_path))
    assert len(back) == 60 and all(a.equals(b) for a, b in zip(rollouts, back))
    for f in files:  # every file is complete: the seeking reader accepts it and the summary is indexed
        with open(f, "rb") as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count > 0


def test_metadata_record_holds_the_run_config(tmp_path):
    _write(tmp_path, _rollouts(3))
    with open(archive_files(tmp_path)[0], "rb") as f:
        meta = list(NonSeekingReader(f).iter_metadata())
    assert [m.name for m in meta] == ["run_config"]
    assert json.loads(meta[0].metadata["config"]) == CONFIG and meta[0].metadata["run"] == "demo"


def test_truncated_file_reads_its_valid_prefix(tmp_path, caplog):
    rollouts = _rollouts(40)
    _write(tmp_path / "full", rollouts, chunk_size=4096)  # many small chunks
    full = archive_files(tmp_path / "full")[0]
    data = full.read_bytes()
    cut = tmp_path / "cut" / "rollouts" / "rollouts-0000.mcap"
    cut.parent.mkdir(parents=True)
    cut.write_bytes(data[: int(len(data) * 0.6)])  # a crash mid-file: no summary, a partial last chunk
    with open(cut, "rb") as f, pytest.raises(Exception):
        list(make_reader(f).iter_messages())  # the seeking reader gives up on it
    back = list(iter_archive(cut))
    assert 0 < len(back) < 40
    assert all(a.equals(b) for a, b in zip(rollouts, back))
    assert "rollouts-0000.mcap: unreadable at or after byte" in caplog.text
    with pytest.raises(ArchiveError, match="rollouts-0000.mcap"):
        list(iter_archive(cut, strict=True))


def test_crashed_part_file_is_recovered_and_numbering_continues(tmp_path):
    rollouts = _rollouts(10)
    crashed = ArchiveWriter(tmp_path, CONFIG, chunk_size=4096)
    crashed.write(rollouts[:6])
    crashed.flush()  # what a learner does after each step; then it dies without close()
    part = tmp_path / "rollouts" / "rollouts-0000.mcap.part"
    assert part.exists()
    assert len(list(iter_archive(tmp_path))) == 6  # a live .part file is readable too
    _write(tmp_path, rollouts[6:])  # the resumed run
    names = [f.name for f in archive_files(tmp_path)]
    assert names == ["rollouts-0000.mcap", "rollouts-0001.mcap"]
    assert [r.scene_id for r in iter_archive(tmp_path)] == [r.scene_id for r in rollouts]


def test_disk_full_names_the_file_and_keeps_the_finished_one(tmp_path):
    w = ArchiveWriter(tmp_path, CONFIG, max_bytes=20_000, chunk_size=4096)
    next_part = tmp_path / "rollouts" / "rollouts-0001.mcap.part"
    os.symlink("/dev/full", next_part)  # every write to it fails with ENOSPC
    with pytest.raises(ArchiveError, match=r"rollouts-0001\.mcap\.part.*disk full"):
        for r in _rollouts(200):
            w.write([r])
        w.close()
    first = archive_files(tmp_path)[0]
    assert first.name == "rollouts-0000.mcap"
    assert len(list(iter_archive(first, strict=True))) > 0


FOXGLOVE_FIELDS = {  # Foxglove's published field numbers (foxglove/schemas)
    "foxglove.CompressedImage": {"timestamp": 1, "data": 2, "format": 3, "frame_id": 4},
    "foxglove.SceneUpdate": {"deletions": 1, "entities": 2},
    "foxglove.SceneEntity": {"timestamp": 1, "frame_id": 2, "id": 3, "lifetime": 4, "frame_locked": 5,
                             "metadata": 6, "cubes": 8, "lines": 11},
    "foxglove.CubePrimitive": {"pose": 1, "size": 2, "color": 3},
    "foxglove.LinePrimitive": {"type": 1, "pose": 2, "thickness": 3, "scale_invariant": 4, "points": 5,
                               "color": 6, "colors": 7, "indices": 8},
    "foxglove.Pose": {"position": 1, "orientation": 2},
    "foxglove.Quaternion": {"x": 1, "y": 2, "z": 3, "w": 4},
    "foxglove.Color": {"r": 1, "g": 2, "b": 3, "a": 4},
    "foxglove.Point3": {"x": 1, "y": 2, "z": 3},
    "foxglove.KeyValuePair": {"key": 1, "value": 2},
    "google.protobuf.Timestamp": {"seconds": 1, "nanos": 2},
}


def test_foxglove_channels_decode_with_their_schemas(tmp_path):
    rollouts = _rollouts(4)
    _write(tmp_path, rollouts)
    schemas, channels, msgs = {}, {}, []
    with open(archive_files(tmp_path)[0], "rb") as f:
        for record in StreamReader(f).records:
            kind = type(record).__name__
            if kind == "Schema":
                schemas[record.id] = record
            elif kind == "Channel":
                channels[record.id] = record
            elif kind == "Message":
                msgs.append(record)
    by_topic = {c.topic: c for c in channels.values()}
    assert set(by_topic) == {ROLLOUTS_TOPIC, BEV_TOPIC, PLAN_TOPIC}
    classes = {}
    for topic, name in ((ROLLOUTS_TOPIC, "magnified.Rollout"), (BEV_TOPIC, "foxglove.CompressedImage"),
                        (PLAN_TOPIC, "foxglove.SceneUpdate")):
        schema = schemas[by_topic[topic].schema_id]
        assert (schema.name, schema.encoding, by_topic[topic].message_encoding) == (name, "protobuf", "protobuf")
        classes.update(classes_from_schema(schema.data))  # self-contained, as Foxglove reads it
    for name, fields in FOXGLOVE_FIELDS.items():
        assert {f.name: f.number for f in classes[name].DESCRIPTOR.fields if f.name in fields} == fields, name

    def decoded(topic, name):
        cid = by_topic[topic].id
        return [classes[name].FromString(m.data) for m in msgs if m.channel_id == cid]

    images = decoded(BEV_TOPIC, "foxglove.CompressedImage")
    assert len(images) == 4 and images[0].format == "png"
    bgr = cv2.imdecode(np.frombuffer(images[0].data, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(bgr[:, :, ::-1], rollouts[0].raster)
    assert images[0].timestamp.seconds * 10**9 + images[0].timestamp.nanos == rollouts[0].created_unix_ns

    scene = decoded(PLAN_TOPIC, "foxglove.SceneUpdate")[1]
    entities = {e.id: e for e in scene.entities}
    assert set(entities) == {"ego", "plan", "agents"}
    assert entities["ego"].cubes[0].size.x == pytest.approx(4.8)
    assert len(entities["agents"].cubes) == 3
    assert entities["agents"].cubes[1].pose.position.x == pytest.approx(rollouts[1].agent_boxes[1, 0])
    line = entities["plan"].lines[0]
    assert len(line.points) == rollouts[1].num_waypoints + 1  # from the ego origin through each waypoint
    assert line.points[-1].x == pytest.approx(rollouts[1].waypoints[-1, 0])
    assert {kv.key: kv.value for kv in entities["plan"].metadata}["actor"] == "actor-1"
    assert decoded(ROLLOUTS_TOPIC, "magnified.Rollout")[2].scene_id == rollouts[2].scene_id


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "magnified.io.archive", "info", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)


def test_info_cli(tmp_path):
    _write(tmp_path, _rollouts(12), max_bytes=30_000)
    out = _cli(str(tmp_path), "--json")
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["channels"] == {ROLLOUTS_TOPIC: 12, BEV_TOPIC: 12, PLAN_TOPIC: 12}
    assert s["actors"] == {"actor-0": 6, "actor-1": 6}
    assert s["policy_version"] == {"min": 0, "max": 2}
    assert s["time_span"]["seconds"] >= 0 and s["truncated_files"] == []
    text = _cli(str(tmp_path / "rollouts"))
    assert text.returncode == 0 and "actors: actor-0 6, actor-1 6" in text.stdout
    assert "policy versions: 0 .. 2" in text.stdout
    missing = _cli(str(tmp_path / "nope"))
    assert missing.returncode == 2 and "nope: no such archive" in missing.stderr


def test_summary_reports_a_cut_file(tmp_path):
    _write(tmp_path, _rollouts(30), chunk_size=4096)
    f = archive_files(tmp_path)[0]
    f.write_bytes(f.read_bytes()[:-2000])
    s = summarize(tmp_path)
    assert s["truncated_files"] == [str(f)] and 0 < s["channels"][ROLLOUTS_TOPIC] <= 30
