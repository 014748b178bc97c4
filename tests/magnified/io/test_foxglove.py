"""The Foxglove views: docs/foxglove/magnified.json names what a real archive has; log times are wall-clock."""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from magnified.io.archive import ArchiveWriter, archive_files
from magnified.io.foxglove import classes_from_schema, foxglove_messages, plan_scene
from magnified.io.rollout_example import example_rollout

ROOT = Path(__file__).resolve().parents[3]
LAYOUT = ROOT / "docs" / "foxglove" / "magnified.json"


def layout_leaves(node) -> list[str]:
    """The panel ids of a layout tree (a panel id, or {first, second, direction})."""
    if isinstance(node, str):
        return [node]
    return layout_leaves(node["first"]) + layout_leaves(node["second"])


def layout_paths(layout: dict) -> dict[str, list[str]]:
    """{panel id: the topics or message paths ("/topic.field") its config names}."""
    named = {}
    for panel, cfg in layout["configById"].items():
        kind = panel.split("!")[0]
        if kind == "Image":
            named[panel] = [cfg["imageMode"]["imageTopic"]]
        elif kind == "3D":
            named[panel] = list(cfg["topics"])
        elif kind == "RawMessages":
            named[panel] = [cfg["topicPath"]]
        elif kind == "Plot":
            named[panel] = [p["value"] for p in cfg["paths"]]
        else:
            raise AssertionError(f"{panel}: a panel kind this test does not know")
    return named


def mcap_schemas(path: Path) -> dict[str, type]:
    """{topic: its message class, rebuilt from the file's own schema as Foxglove does} of one MCAP file."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        out[channel.topic] = classes_from_schema(schema.data)[schema.name]
    return out


def check_paths(paths: list[str], schemas: dict[str, type], where: str) -> None:
    """Each "/topic" or "/topic.a.b" names a channel of the file and, after the dot, fields of its schema."""
    for path in paths:
        topic, *fields = path.split(".")
        assert topic in schemas, f"{where} has no channel {topic} (layout path {path})"
        descriptor = schemas[topic].DESCRIPTOR
        for name in fields:
            field = descriptor.fields_by_name.get(name)
            assert field is not None, f"{path}: {descriptor.full_name} has no field {name!r}"
            descriptor = field.message_type


def test_layout_is_foxglove_json_naming_what_the_archive_writes(tmp_path):
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout", "globalVariables", "playbackConfig"} <= set(layout)
    assert sorted(layout_leaves(layout["layout"])) == sorted(layout["configById"]), "every panel placed once"
    named = layout_paths(layout)
    kinds = {panel.split("!")[0] for panel in named}
    assert kinds == {"Image", "3D", "RawMessages", "Plot"}  # the BEV, the plan scene and the rollout fields
    with ArchiveWriter(tmp_path, {"layout": True}, run="layout") as w:
        w.write([example_rollout(i, num_agents=2) for i in range(3)])
    (path,) = archive_files(tmp_path)
    schemas = mcap_schemas(path)
    for panel, paths in named.items():
        check_paths(paths, schemas, f"{path} ({panel})")
    assert {p.split(".")[0] for ps in named.values() for p in ps} == set(schemas), "every channel has a panel"


def test_archive_log_times_are_the_wall_clock_of_sampling(tmp_path):
    before = time.time_ns()
    sampled = [example_rollout(i) for i in range(3)]  # stamped with the wall clock when made
    unset = dataclasses.replace(example_rollout(9), created_unix_ns=0)  # a sender that left it out
    with ArchiveWriter(tmp_path, {}, run="clock") as w:
        w.write(sampled + [unset])
    after = time.time_ns()
    (path,) = archive_files(tmp_path)
    schemas = mcap_schemas(path)
    with open(path, "rb") as f:
        records = list(make_reader(f).iter_messages(log_time_order=False))
    assert len(records) == 4 * 3
    for schema, channel, message in records:
        assert before <= message.log_time <= after, (channel.topic, message.log_time)
        assert message.publish_time == message.log_time
        decoded = schemas[channel.topic].FromString(message.data)
        stamps = [decoded.timestamp] if channel.topic == "/bev" else \
            [e.timestamp for e in decoded.entities] if channel.topic == "/plan" else []
        for stamp in stamps:  # the header stamps agree with the log time
            assert stamp.seconds * 10**9 + stamp.nanos == message.log_time
    by_scene = {}
    for schema, channel, message in records:
        if channel.topic == "/rollouts":
            by_scene[schemas[channel.topic].FromString(message.data).scene_id] = message.log_time
    assert [by_scene[r.scene_id] for r in sampled] == [r.created_unix_ns for r in sampled]


def test_a_closed_loop_plan_draws_its_executed_path_beside_the_plan():
    driven = np.array([[1.0, 0.0], [2.0, 0.1], [3.0, 0.3]], np.float32)
    r = dataclasses.replace(example_rollout(3), mode="closed_loop", episode_id="e", replan_index=1,
                            executed_xy=driven)
    scene = foxglove_messages()["foxglove.SceneUpdate"].FromString(plan_scene(r))
    entities = {e.id: e for e in scene.entities}
    assert set(entities) == {"ego", "plan", "agents", "executed"}
    points = [(p.x, p.y) for p in entities["executed"].lines[0].points]
    np.testing.assert_allclose(points, [(0.0, 0.0)] + driven.tolist(), atol=1e-6)
    open_loop = foxglove_messages()["foxglove.SceneUpdate"].FromString(plan_scene(example_rollout(3)))
    assert {e.id for e in open_loop.entities} == {"ego", "plan", "agents"}
