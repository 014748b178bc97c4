"""TFRecord framing: write and read length/CRC-framed records, checked with masked CRC-32C."""
from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Iterable, Iterator

import numpy as np
from magnified.errors import MagnifiedError

log = logging.getLogger(__name__)

# A record: uint64 length, uint32 masked_crc32c(length), data, uint32 masked_crc32c(data); little-endian.
_HEADER = struct.Struct("<QI")  # 12 bytes
_FOOTER = struct.Struct("<I")  # 4 bytes
HEADER_BYTES = _HEADER.size
FOOTER_BYTES = _FOOTER.size
_MASK_DELTA = 0xA282EAD8
_CRC32C_POLY = 0x82F63B78  # Castagnoli, bit-reflected


class TFRecordError(MagnifiedError, ValueError):
    """A record that is truncated or fails its CRC; names the file and the record's byte offset."""

    def __init__(self, path: str | os.PathLike, offset: int, problem: str):
        self.path = str(path)
        self.offset = int(offset)
        self.problem = problem
        super().__init__(f"{self.path}: record at byte offset {self.offset}: {problem}")


# ----------------------------------------------------------------------------- CRC-32C


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ _CRC32C_POLY if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc32c_python(data: bytes) -> int:
    """CRC-32C of `data` with a pure-Python table (slow; the fallback when google_crc32c is absent)."""
    crc = 0xFFFFFFFF
    table = _TABLE
    for b in data:
        crc = table[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:  # the google-crc32c wheel: a C implementation (it has its own slow fallback, reported below)
    import google_crc32c as _gcrc

    def crc32c(data: bytes) -> int:
        """CRC-32C (Castagnoli) of `data`."""
        return _gcrc.value(bytes(data) if isinstance(data, memoryview) else data)

    CRC_BACKEND = f"google_crc32c ({_gcrc.implementation})"
except ImportError:  # pragma: no cover - exercised only where the wheel is missing
    crc32c = crc32c_python
    CRC_BACKEND = "python"


def mask_crc(crc: int) -> int:
    """TFRecord's CRC mask: ((crc >> 15) | (crc << 17)) + 0xa282ead8, mod 2^32."""
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
    return mask_crc(crc32c(data))


# ----------------------------------------------------------------------------- skip-mode bookkeeping


@dataclass
class BadRecords:
    """Records skipped in skip mode: `count` of them and one error message each (file and offset)."""

    count: int = 0
    messages: list[str] = field(default_factory=list)

    def add(self, err: Exception) -> None:
        self.count += 1
        self.messages.append(str(err))
        log.warning("skipping bad record: %s", err)


# ----------------------------------------------------------------------------- writing


def encode_record(data: bytes) -> bytes:
    """One framed record: header, data and footer."""
    length = struct.pack("<Q", len(data))
    return length + _FOOTER.pack(masked_crc32c(length)) + data + _FOOTER.pack(masked_crc32c(data))


class TFRecordWriter:
    """Writes records to `path` atomically: a hidden temporary file is renamed on close.

    with TFRecordWriter(path) as w: offset = w.write(data)
    A `with` block that raises leaves no file behind.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.tmp-{os.getpid()}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO | None = open(self._tmp, "wb")
        self._offset = 0

    def write(self, data: bytes) -> int:
        """Append one record; returns its byte offset in the file."""
        if self._f is None:
            raise ValueError(f"{self.path}: writer is closed")
        rec = encode_record(data)
        self._f.write(rec)
        offset, self._offset = self._offset, self._offset + len(rec)
        return offset

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            os.replace(self._tmp, self.path)

    def abort(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "TFRecordWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.abort() if exc_type is not None else self.close()


def write_records(path: str | os.PathLike, records: Iterable[bytes]) -> list[int]:
    """Write `records` to `path` (atomically); returns each record's byte offset."""
    with TFRecordWriter(path) as w:
        return [w.write(r) for r in records]


# ----------------------------------------------------------------------------- reading


def _read_header(f: BinaryIO, path, offset: int, size: int, check_crc: bool) -> int | None:
    """The data length of the record at `offset` (f positioned there); None at a clean end of file."""
    header = f.read(HEADER_BYTES)
    if not header:
        return None
    if len(header) < HEADER_BYTES:
        raise TFRecordError(path, offset, f"truncated header ({len(header)} of {HEADER_BYTES} bytes)")
    length, length_crc = _HEADER.unpack(header)
    if check_crc and masked_crc32c(header[:8]) != length_crc:
        raise TFRecordError(path, offset, "bad length CRC (not a TFRecord file, or corrupt)")
    end = offset + HEADER_BYTES + length + FOOTER_BYTES
    if end > size:  # checked before reading, so a garbage length never allocates
        raise TFRecordError(path, offset, f"truncated data (record needs {end - offset} bytes, "
                                          f"file has {size - offset} from here)")
    return length


def _read_body(f: BinaryIO, path, offset: int, length: int, check_crc: bool) -> bytes:
    data = f.read(length)
    footer = f.read(FOOTER_BYTES)
    if len(data) < length or len(footer) < FOOTER_BYTES:
        raise TFRecordError(path, offset, "truncated data")
    if check_crc and masked_crc32c(data) != _FOOTER.unpack(footer)[0]:
        raise TFRecordError(path, offset, "bad data CRC")
    return data


def iter_records(path: str | os.PathLike, *, check_crc: bool = True, skip_bad: bool = False,
                 bad: BadRecords | None = None) -> Iterator[tuple[int, bytes]]:
    """Yield (byte offset, data) for each record of `path`, in order.

    A bad record raises TFRecordError. With skip_bad, it is counted in `bad` instead: after a
    bad data CRC reading goes on with the next record; after a bad length CRC or a truncation
    the framing cannot be trusted, so the rest of the file is dropped (counted once).
    """
    bad = bad if bad is not None else BadRecords()
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        offset = 0
        while True:
            try:
                length = _read_header(f, path, offset, size, check_crc)
            except TFRecordError as e:
                if not skip_bad:
                    raise
                bad.add(e)
                return
            if length is None:
                return
            try:
                data = _read_body(f, path, offset, length, check_crc)
            except TFRecordError as e:
                if not skip_bad:
                    raise
                bad.add(e)
                if e.problem.startswith("truncated"):
                    return
                data = None
            if data is not None:
                yield offset, data
            offset += HEADER_BYTES + length + FOOTER_BYTES


def read_record(path: str | os.PathLike, offset: int, *, check_crc: bool = True) -> bytes:
    """The data of the one record at byte `offset` of `path` (opens and closes the file)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        f.seek(offset)
        length = _read_header(f, path, offset, size, check_crc)
        if length is None:
            raise TFRecordError(path, offset, "no record here (end of file)")
        return _read_body(f, path, offset, length, check_crc)


def index_records(path: str | os.PathLike, *, verify_data: bool = False, skip_bad: bool = False,
                  bad: BadRecords | None = None) -> np.ndarray:
    """(N,) int64 byte offsets of the records of `path`.

    Without verify_data only the headers are read (lengths and their CRCs), seeking past the
    data, so indexing is cheap; data CRCs are then checked when a record is read. With
    verify_data every data CRC is checked now, and in skip mode bad records are left out.
    """
    if verify_data:
        return np.array([off for off, _ in iter_records(path, skip_bad=skip_bad, bad=bad)], np.int64)
    bad = bad if bad is not None else BadRecords()
    offsets = []
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        offset = 0
        while True:
            try:
                length = _read_header(f, path, offset, size, check_crc=True)
            except TFRecordError as e:
                if not skip_bad:
                    raise
                bad.add(e)
                break
            if length is None:
                break
            offsets.append(offset)
            offset += HEADER_BYTES + length + FOOTER_BYTES
            f.seek(offset)
    return np.array(offsets, np.int64)
