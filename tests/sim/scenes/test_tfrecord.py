"""TFRecord framing: CRC-32C implementations, round trips, and errors naming file and byte offset."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from sim.scenes import tfrecord
from sim.scenes.tfrecord import (BadRecords, TFRecordError, TFRecordWriter, crc32c, crc32c_python, encode_record,
                          index_records, iter_records, mask_crc, masked_crc32c, read_record, write_records)

RECORDS = [b"first", b"", bytes(range(256)) * 40, b"last record"]


def test_crc32c_check_value_and_both_implementations_agree():
    assert crc32c_python(b"123456789") == 0xE3069283  # the standard CRC-32C check value
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c_python(b"") == crc32c(b"") == 0
    rng = np.random.default_rng(0)
    for n in (1, 7, 8, 63, 1000, 4099):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c_python(data) == crc32c(data), n


def test_mask_matches_the_tfrecord_formula():
    for crc in (0, 1, 0xE3069283, 0xFFFFFFFF):
        rot = ((crc >> 15) | (crc << 17)) % 2**32
        assert mask_crc(crc) == (rot + 0xA282EAD8) % 2**32
    rec = encode_record(b"abc")
    length, length_crc = struct.unpack("<QI", rec[:12])
    assert length == 3 and length_crc == masked_crc32c(rec[:8])
    assert rec[12:15] == b"abc" and struct.unpack("<I", rec[15:])[0] == masked_crc32c(b"abc")


def test_write_iterate_index_and_read_back(tmp_path):
    path = tmp_path / "r.tfrecord"
    offsets = write_records(path, RECORDS)
    assert offsets[0] == 0 and offsets[1] == 12 + 5 + 4
    assert path.stat().st_size == sum(16 + len(r) for r in RECORDS)
    assert list(iter_records(path)) == list(zip(offsets, RECORDS))
    assert index_records(path).tolist() == offsets
    assert index_records(path, verify_data=True).tolist() == offsets
    assert [read_record(path, o) for o in reversed(offsets)] == RECORDS[::-1]
    empty = tmp_path / "empty.tfrecord"
    write_records(empty, [])
    assert list(iter_records(empty)) == [] and len(index_records(empty)) == 0


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "w.tfrecord"
    with pytest.raises(RuntimeError):
        with TFRecordWriter(path) as w:
            w.write(b"x")
            raise RuntimeError("generator failed")
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary
    with TFRecordWriter(path) as w:
        assert [w.write(b"a"), w.write(b"bb")] == [0, 17]
        assert not path.exists()  # appears only on close
    assert [d for _, d in iter_records(path)] == [b"a", b"bb"]


def _corrupt(path, at: int) -> None:
    raw = bytearray(path.read_bytes())
    raw[at] ^= 0x55
    path.write_bytes(bytes(raw))


def test_bad_data_crc_names_file_and_offset_and_skip_mode_continues(tmp_path):
    path = tmp_path / "d.tfrecord"
    offsets = write_records(path, RECORDS)
    _corrupt(path, offsets[2] + 12 + 100)  # a byte inside record 2's data
    msg = f"{path}: record at byte offset {offsets[2]}: bad data CRC"
    with pytest.raises(TFRecordError, match=msg) as info:
        list(iter_records(path))
    assert isinstance(info.value, ValueError) and info.value.offset == offsets[2] and info.value.path == str(path)
    with pytest.raises(TFRecordError, match=msg):
        read_record(path, offsets[2])
    assert read_record(path, offsets[3]) == RECORDS[3]  # the framing is intact
    assert index_records(path).tolist() == offsets  # headers only: the data is not read
    with pytest.raises(TFRecordError, match=msg):
        index_records(path, verify_data=True)
    bad = BadRecords()
    got = list(iter_records(path, skip_bad=True, bad=bad))
    assert [d for _, d in got] == [RECORDS[0], RECORDS[1], RECORDS[3]]
    assert bad.count == 1 and str(offsets[2]) in bad.messages[0]
    bad = BadRecords()
    kept = index_records(path, verify_data=True, skip_bad=True, bad=bad)
    assert kept.tolist() == [offsets[0], offsets[1], offsets[3]]
    assert bad.count == 1
    assert list(iter_records(path, check_crc=False))[2][1] != RECORDS[2]  # unchecked reads take it as-is


def test_bad_length_crc_stops_the_file(tmp_path):
    path = tmp_path / "l.tfrecord"
    offsets = write_records(path, RECORDS)
    _corrupt(path, offsets[1] + 2)  # a byte of record 1's length
    with pytest.raises(TFRecordError, match=f"record at byte offset {offsets[1]}: bad length CRC"):
        list(iter_records(path))
    with pytest.raises(TFRecordError, match=f"offset {offsets[1]}: bad length CRC"):
        index_records(path)
    bad = BadRecords()
    assert [d for _, d in iter_records(path, skip_bad=True, bad=bad)] == [RECORDS[0]]
    assert bad.count == 1
    assert index_records(path, skip_bad=True, bad=BadRecords()).tolist() == [0]


@pytest.mark.parametrize("cut, problem", [(3, "truncated header"), (12 + 50, "truncated data"),
                                          (16 + len(RECORDS[2]) - 2, "truncated data")])
def test_truncated_file_names_the_last_record(tmp_path, cut, problem):
    path = tmp_path / "t.tfrecord"
    offsets = write_records(path, RECORDS[:3])
    path.write_bytes(path.read_bytes()[:offsets[2] + cut])
    with pytest.raises(TFRecordError, match=f"{path}: record at byte offset {offsets[2]}: {problem}"):
        list(iter_records(path))
    with pytest.raises(TFRecordError, match=f"offset {offsets[2]}: {problem}"):
        index_records(path)
    bad = BadRecords()
    assert [d for _, d in iter_records(path, skip_bad=True, bad=bad)] == RECORDS[:2]
    assert bad.count == 1


def test_a_file_that_is_not_a_tfrecord(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("this is a plain text file, not a TFRecord shard\n" * 3)
    with pytest.raises(TFRecordError, match=f"{path}: record at byte offset 0: bad length CRC"):
        list(iter_records(path))
    with pytest.raises(TFRecordError, match="offset 0: truncated header"):
        (tmp_path / "tiny").write_bytes(b"abc")
        list(iter_records(tmp_path / "tiny"))


def test_backend_is_reported():
    assert tfrecord.CRC_BACKEND.startswith(("google_crc32c", "python"))
