"""Foxglove views of rollouts: the schemas as descriptor sets, the BEV image and the plan's SceneUpdate."""
from __future__ import annotations

import functools
import math
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from magnified.io.protos import compile_protos
from magnified.io.rollout import RolloutData


PROTOS_DIR = Path(__file__).resolve().parent / "protos"


# ----------------------------------------------------------------------------- schemas


def descriptor_set(message_class: type) -> bytes:
    """A serialised FileDescriptorSet holding the message's file and all it imports (MCAP protobuf schema data)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


@functools.lru_cache(maxsize=None)
def foxglove_messages() -> dict[str, type]:
    """Classes of magnified/io/protos/foxglove/*.proto, compiled with protobuf's well-known types on the path."""
    names = tuple(sorted(f"foxglove/{p.name}" for p in (PROTOS_DIR / "foxglove").glob("*.proto")))
    return compile_protos(PROTOS_DIR, names)


def classes_from_schema(schema_data: bytes) -> dict[str, type]:
    """Message classes rebuilt from an MCAP protobuf schema (a FileDescriptorSet), as a viewer would."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return dict(message_factory.GetMessageClassesForFiles([fd.name for fd in fds.file], pool))


# ----------------------------------------------------------------------------- Foxglove views


def _stamp(msg, unix_ns: int) -> None:
    msg.seconds, msg.nanos = divmod(int(unix_ns), 1_000_000_000)


def _cube(cube, box, rgba) -> None:
    """box: x, y, length, width, heading in the ego frame [m, rad]; drawn 1.5 m tall."""
    x, y, length, width, heading = (float(v) for v in box)
    cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = x, y, 0.75
    cube.pose.orientation.z, cube.pose.orientation.w = math.sin(heading / 2), math.cos(heading / 2)
    cube.size.x, cube.size.y, cube.size.z = length, width, 1.5
    cube.color.r, cube.color.g, cube.color.b, cube.color.a = rgba


def bev_image(r: RolloutData, png: bytes, stamp_ns: int | None = None) -> bytes:
    """The /bev message: a foxglove.CompressedImage of the rollout's raster, stamped `stamp_ns` (default:
    the rollout's creation time)."""
    img = foxglove_messages()["foxglove.CompressedImage"](frame_id="bev", data=png, format="png")
    _stamp(img.timestamp, r.created_unix_ns if stamp_ns is None else stamp_ns)
    return img.SerializeToString()


def plan_scene(r: RolloutData, stamp_ns: int | None = None) -> bytes:
    """The /plan message: a foxglove.SceneUpdate with the ego box, the plan polyline, the other agents and,
    for a closed-loop rollout, the path executed on the plan (cyan), stamped `stamp_ns` (default: the rollout's creation time)."""
    fox = foxglove_messages()
    stamp_ns = r.created_unix_ns if stamp_ns is None else stamp_ns
    update = fox["foxglove.SceneUpdate"]()
    labels = {"actor": r.actor_id, "scene": r.scene_id, "policy_version": str(r.policy_version),
              "parse": r.parse_status, "reward": f"{float(r.token_rewards.sum()):.3f}"}
    entities = ("ego", "plan", "agents") + (("executed",) if len(r.executed_xy) else ())
    for entity_id in entities:
        entity = update.entities.add(frame_id="ego", id=entity_id)
        _stamp(entity.timestamp, stamp_ns)
        for key, value in labels.items():
            entity.metadata.add(key=key, value=value)
        if entity_id == "ego":
            _cube(entity.cubes.add(), r.ego_box, (0.1, 0.9, 0.1, 0.9))
        elif entity_id == "agents":
            for box in r.agent_boxes:
                _cube(entity.cubes.add(), box, (0.2, 0.4, 1.0, 0.8))
        elif entity_id == "executed":  # closed loop: the path driven on this plan, beside the plan
            line = entity.lines.add(type=0, thickness=0.2, scale_invariant=False)
            line.pose.orientation.w = 1.0
            for x, y in [(0.0, 0.0)] + r.executed_xy.tolist():
                line.points.add(x=x, y=y, z=0.15)
                line.colors.add(r=0.1, g=0.9, b=1.0, a=1.0)
        else:
            line = entity.lines.add(type=0, thickness=0.3, scale_invariant=False)
            line.pose.orientation.w = 1.0
            bad = [False] + [bool(c > 0 or o) for c, o in zip(r.overlap_counts, r.offroad)]
            for (x, y), flagged in zip([(0.0, 0.0)] + r.waypoints.tolist(), bad):
                line.points.add(x=x, y=y, z=0.1)
                line.colors.add(r=1.0, g=0.1 if flagged else 0.8, b=0.1, a=1.0)
    return update.SerializeToString()
