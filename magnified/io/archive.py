"""MCAP rollout archive: a rotating, crash-tolerant writer with Foxglove channels, a reader, and `info`."""
from __future__ import annotations

import argparse
import datetime
import errno
import json
import logging
import os
import re
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Iterable, Iterator

from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from magnified.io.foxglove import bev_image, descriptor_set, foxglove_messages, plan_scene
from magnified.io.rollout import RolloutData, RolloutLimits, RolloutRejected, messages
from magnified.errors import MagnifiedError


log = logging.getLogger(__name__)

ROLLOUTS_TOPIC, BEV_TOPIC, PLAN_TOPIC = "/rollouts", "/bev", "/plan"
FILE_PATTERN = re.compile(r"^rollouts-(\d{4,})\.mcap(\.part)?$")
_ARCHIVE_LIMITS = RolloutLimits(vocab_size=None)  # the writer's own data: the vocabulary is unknown here


class ArchiveError(MagnifiedError, RuntimeError):
    """An archive file cannot be written or read; the message names the file."""


_NO_SPACE = {errno.ENOSPC: " (disk full: no space left on the device; the complete chunks before it stay readable)",
             errno.EDQUOT: " (disk quota used up; the complete chunks before it stay readable)",
             errno.EFBIG: " (file too large: past the file size limit, ulimit -f; the complete chunks before it "
                          "stay readable)"}


# ----------------------------------------------------------------------------- writing


def log_time_ns(r: RolloutData) -> int:
    """A rollout's MCAP log time: the wall clock when its plan was sampled, or now if the sender left it unset."""
    t = int(r.created_unix_ns)
    return t if t > 0 else time.time_ns()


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
                t = log_time_ns(r)
                for topic, data in ((ROLLOUTS_TOPIC, msg.SerializeToString()),
                                    (BEV_TOPIC, bev_image(r, msg.raster_png, t)), (PLAN_TOPIC, plan_scene(r, t))):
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
