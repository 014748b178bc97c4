"""MCAP rollout archive: a rotating, crash-tolerant writer with Foxglove channels, a reader, and `info`."""
from __future__ import annotations

import argparse
import datetime
import errno
import functools
import json
import logging
import math
import os
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Iterable, Iterator

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from magnified.io.protos import compile_protos
from magnified.io.rollout import RolloutData, RolloutLimits, RolloutRejected, messages

log = logging.getLogger(__name__)

ROLLOUTS_TOPIC, BEV_TOPIC, PLAN_TOPIC = "/rollouts", "/bev", "/plan"
PROTOS_DIR = Path(__file__).resolve().parent / "protos"
FILE_PATTERN = re.compile(r"^rollouts-(\d{4,})\.mcap(\.part)?$")
_ARCHIVE_LIMITS = RolloutLimits(vocab_size=None)  # the writer's own data: the vocabulary is unknown here


class ArchiveError(RuntimeError):
    """An archive file cannot be written or read; the message names the file."""


_NO_SPACE = {errno.ENOSPC: " (disk full: no space left on the device; the complete chunks before it stay readable)",
             errno.EDQUOT: " (disk quota used up; the complete chunks before it stay readable)",
             errno.EFBIG: " (file too large: past the file size limit, ulimit -f; the complete chunks before it "
                          "stay readable)"}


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


def bev_image(r: RolloutData, png: bytes) -> bytes:
    """The /bev message: a foxglove.CompressedImage of the rollout's raster."""
    img = foxglove_messages()["foxglove.CompressedImage"](frame_id="bev", data=png, format="png")
    _stamp(img.timestamp, r.created_unix_ns)
    return img.SerializeToString()


def plan_scene(r: RolloutData) -> bytes:
    """The /plan message: a foxglove.SceneUpdate with the ego box, the plan polyline and the other agents."""
    fox = foxglove_messages()
    update = fox["foxglove.SceneUpdate"]()
    labels = {"actor": r.actor_id, "scene": r.scene_id, "policy_version": str(r.policy_version),
              "parse": r.parse_status, "reward": f"{float(r.token_rewards.sum()):.3f}"}
    for entity_id in ("ego", "plan", "agents"):
        entity = update.entities.add(frame_id="ego", id=entity_id)
        _stamp(entity.timestamp, r.created_unix_ns)
        for key, value in labels.items():
            entity.metadata.add(key=key, value=value)
        if entity_id == "ego":
            _cube(entity.cubes.add(), r.ego_box, (0.1, 0.9, 0.1, 0.9))
        elif entity_id == "agents":
            for box in r.agent_boxes:
                _cube(entity.cubes.add(), box, (0.2, 0.4, 1.0, 0.8))
        else:
            line = entity.lines.add(type=0, thickness=0.3, scale_invariant=False)
            line.pose.orientation.w = 1.0
            bad = [False] + [bool(c > 0 or o) for c, o in zip(r.overlap_counts, r.offroad)]
            for (x, y), flagged in zip([(0.0, 0.0)] + r.waypoints.tolist(), bad):
                line.points.add(x=x, y=y, z=0.1)
                line.colors.add(r=1.0, g=0.1 if flagged else 0.8, b=0.1, a=1.0)
    return update.SerializeToString()


# ----------------------------------------------------------------------------- writing


class ArchiveWriter:
    """Writes RUN/rollouts/rollouts-NNNN.mcap: zstd chunks, rotated past `max_bytes`, each file written under
    a .part name and renamed when complete. Numbering continues after files already there (a resumed run)."""

    def __init__(self, run_dir: str | os.PathLike, config: dict, max_bytes: int = 256 * 2**20,
                 chunk_size: int = 2**20, run: str = ""):
        self.directory = Path(run_dir) / "rollouts"
        self.config_json = json.dumps(config, sort_keys=True, default=str)
        self.max_bytes, self.run = int(max_bytes), run
        self.chunk_size = max(4096, min(int(chunk_size), self.max_bytes // 4))  # rotation sees whole chunks
        self.files: list[Path] = []  # completed files, in order
        self.messages_written = 0
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ArchiveError(f"{self.directory}: cannot create the archive directory: {e}") from e
        self._index = self._recover()
        self._writer: Writer | None = None
        self._closed = False
        self._open()  # at once, so a bad directory fails at start-up

    def _recover(self) -> int:
        """Rename .part files a crash left behind (their complete chunks are readable); return the next index."""
        last = -1
        for path in sorted(self.directory.iterdir()):
            m = FILE_PATTERN.match(path.name)
            if not m:
                continue
            last = max(last, int(m.group(1)))
            if m.group(2):
                final = path.with_name(path.name[: -len(".part")])
                log.warning("archive: %s was left by an interrupted run; renaming it to %s", path, final.name)
                os.replace(path, final)
        return last + 1

    @property
    def path(self) -> Path:
        """The final name of the file being written."""
        return self.directory / f"rollouts-{self._index:04d}.mcap"

    @property
    def _part(self) -> Path:
        return self.path.with_name(self.path.name + ".part")

    def _fail(self, e: OSError, doing: str):
        hint = _NO_SPACE.get(getattr(e, "errno", None), "")
        return ArchiveError(f"{self._part}: cannot {doing} the MCAP archive{hint}: {e}")

    def _open(self) -> None:
        try:
            self._stream = open(self._part, "wb")
            w = Writer(self._stream, chunk_size=self.chunk_size, compression=CompressionType.ZSTD)
            w.start(profile="", library="magnified")
            fox = foxglove_messages()
            rollout_cls = messages()["magnified.Rollout"]
            schemas = {name: w.register_schema(name=name, encoding="protobuf", data=descriptor_set(cls))
                       for name, cls in (("magnified.Rollout", rollout_cls),
                                         ("foxglove.CompressedImage", fox["foxglove.CompressedImage"]),
                                         ("foxglove.SceneUpdate", fox["foxglove.SceneUpdate"]))}
            self._channels = {
                ROLLOUTS_TOPIC: w.register_channel(ROLLOUTS_TOPIC, "protobuf", schemas["magnified.Rollout"]),
                BEV_TOPIC: w.register_channel(BEV_TOPIC, "protobuf", schemas["foxglove.CompressedImage"]),
                PLAN_TOPIC: w.register_channel(PLAN_TOPIC, "protobuf", schemas["foxglove.SceneUpdate"]),
            }
            w.add_metadata("run_config", {"run": self.run, "config": self.config_json,
                                          "file_index": str(self._index)})
            self._writer = w
        except OSError as e:
            self._discard_part()
            raise self._fail(e, "open") from e

    def _discard_part(self) -> None:
        """Close and remove a file that failed before it held a message: nothing in it is worth recovering."""
        try:
            self._stream.close()
        except (OSError, AttributeError):  # unflushable header bytes; or open() itself failed
            pass
        try:
            self._part.unlink()
        except OSError:
            pass

    def write(self, rollouts: Iterable[RolloutData]) -> None:
        """Append rollouts (one message on each channel per rollout); rotate when the file is full."""
        if self._closed:
            raise ArchiveError(f"{self.directory}: the archive writer is closed")
        try:
            for r in rollouts:
                if self._writer is None:  # the next file opens on its first message
                    self._open()
                msg = r.to_proto()
                t = int(r.created_unix_ns)
                for topic, data in ((ROLLOUTS_TOPIC, msg.SerializeToString()),
                                    (BEV_TOPIC, bev_image(r, msg.raster_png)), (PLAN_TOPIC, plan_scene(r))):
                    self._writer.add_message(self._channels[topic], log_time=t, data=data, publish_time=t,
                                             sequence=self.messages_written)
                    self.messages_written += 1
            if self._stream.tell() >= self.max_bytes:
                self._finish()
                self._index += 1
        except OSError as e:
            raise self._abandon(e, "write") from e

    def flush(self) -> None:
        """End the current chunk and flush it: what was written so far survives a crash."""
        if self._writer is not None:
            try:
                self._writer.flush()
            except OSError as e:
                raise self._abandon(e, "flush") from e

    def _finish(self) -> None:
        w, self._writer = self._writer, None
        try:
            w.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
            self._stream.close()
            os.replace(self._part, self.path)
        except OSError as e:
            raise self._abandon(e, "finish") from e
        self.files.append(self.path)

    def _abandon(self, e: OSError, doing: str) -> ArchiveError:
        """After a failed write keep the file as it is (its complete chunks stay readable, the next start
        renames it) and go on in a new file: writing on would put bytes after a torn chunk, and reopening
        this name would truncate it. Returns the error to raise."""
        error = self._fail(e, doing)
        self._writer = None
        try:
            self._stream.close()
        except OSError:
            pass  # the buffered bytes cannot be written either; the error says why
        self._index += 1
        return error

    def close(self) -> None:
        self._closed = True
        if self._writer is not None:
            self._finish()

    def __enter__(self) -> ArchiveWriter:
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.close()
        except ArchiveError:
            if exc[0] is None:
                raise


# ----------------------------------------------------------------------------- reading


def archive_files(path: str | os.PathLike) -> list[Path]:
    """The archive files of a file, a RUN/rollouts directory or a RUN directory, in order."""
    path = Path(path)
    if path.is_file():
        return [path]
    if (path / "rollouts").is_dir():
        path = path / "rollouts"
    if not path.is_dir():
        raise ArchiveError(f"{path}: no such archive file or directory")
    return sorted(p for p in path.iterdir() if FILE_PATTERN.match(p.name))


def iter_records(path: Path, topics: Iterable[str] | None = None, strict: bool = False):
    """(schema, channel, message) of one file in file order, with the non-seeking reader.

    A file cut off by a crash (or damaged) yields its messages up to the last complete chunk, then logs a
    warning naming the file and the byte offset; with strict=True it raises ArchiveError instead.
    """
    with open(path, "rb") as f:
        records = NonSeekingReader(f, validate_crcs=True, record_size_limit=2**31).iter_messages(
            topics=list(topics) if topics else None, log_time_order=False)
        count = 0
        while True:
            try:
                item = next(records)
            except StopIteration:
                return
            except Exception as e:  # truncation or corruption: EndOfFile, CRC, struct, zstd errors
                where = f"{path}: unreadable at or after byte {f.tell()} ({type(e).__name__}: {e})"
                if strict:
                    raise ArchiveError(where) from e
                log.warning("%s; kept the %d messages before it", where, count)
                yield None  # tells the caller the file was cut short
                return
            count += 1
            yield item


def iter_archive(path: str | os.PathLike, strict: bool = False) -> Iterator[RolloutData]:
    """Every rollout of an archive (file or directory), validated; a truncated file gives its valid prefix."""
    cls = messages()["magnified.Rollout"]
    for file in archive_files(path):
        for item in iter_records(file, [ROLLOUTS_TOPIC], strict):
            if item is None:
                break
            _, _, message = item
            try:
                yield RolloutData.from_proto(cls.FromString(message.data), _ARCHIVE_LIMITS)
            except Exception as e:
                reason = e.reason if isinstance(e, RolloutRejected) else "decode"
                where = f"{file}: rollout at log time {message.log_time} is invalid ({reason}: {e})"
                if strict:
                    raise ArchiveError(where) from e
                log.warning("%s; skipped", where)


def summarize(path: str | os.PathLike) -> dict:
    """Counts per channel and per actor, the policy-version range and the time span of an archive."""
    cls = messages()["magnified.Rollout"]
    channels, actors, bad = Counter(), Counter(), Counter()
    versions, times, truncated, files = [], [], [], archive_files(path)
    for file in files:
        for item in iter_records(file):
            if item is None:
                truncated.append(str(file))
                break
            _, channel, message = item
            channels[channel.topic] += 1
            times.append(message.log_time)
            if channel.topic == ROLLOUTS_TOPIC:
                try:
                    r = cls.FromString(message.data)
                except Exception:
                    bad["decode"] += 1
                    continue
                actors[r.actor_id] += 1
                versions.append(r.policy_version)
    start, end = (min(times), max(times)) if times else (None, None)
    return {"files": [str(f) for f in files], "truncated_files": truncated, "channels": dict(channels),
            "actors": dict(sorted(actors.items())), "undecodable_rollouts": sum(bad.values()),
            "policy_version": {"min": min(versions), "max": max(versions)} if versions else None,
            "time_span": {"start_unix_ns": start, "end_unix_ns": end,
                          "seconds": (end - start) / 1e9 if times else 0.0}}


def _iso(unix_ns: int) -> str:
    return datetime.datetime.fromtimestamp(unix_ns / 1e9, datetime.timezone.utc).isoformat(timespec="milliseconds")


def format_summary(s: dict) -> str:
    lines = [f"files: {len(s['files'])}" + (f" ({len(s['truncated_files'])} cut short: "
                                              f"{', '.join(s['truncated_files'])})" if s["truncated_files"] else "")]
    lines.append("channels: " + (", ".join(f"{t} {n}" for t, n in sorted(s["channels"].items())) or "none"))
    lines.append("actors: " + (", ".join(f"{a} {n}" for a, n in s["actors"].items()) or "none"))
    v = s["policy_version"]
    lines.append(f"policy versions: {v['min']} .. {v['max']}" if v else "policy versions: none")
    t = s["time_span"]
    lines.append(f"time span: {_iso(t['start_unix_ns'])} .. {_iso(t['end_unix_ns'])} ({t['seconds']:.1f} s)"
                 if t["start_unix_ns"] is not None else "time span: empty")
    if s["undecodable_rollouts"]:
        lines.append(f"undecodable rollouts: {s['undecodable_rollouts']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m magnified.io.archive", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="summarise an archive file, RUN/rollouts or RUN")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    try:
        summary = summarize(args.path)
    except ArchiveError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
