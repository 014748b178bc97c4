"""Fuzzing the file readers with Hypothesis: mutated MCAP archives, checkpoints and weight blobs.

Each mutated file either reads (the valid prefix, for an archive) or raises the reader's documented error,
naming the file: ArchiveError, CheckpointError, WeightsRefused. Nothing is ever unpickled.
"""
from __future__ import annotations

import contextlib
import functools
import json
import pickle
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzzing import mutated

FUZZ = settings(max_examples=120, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
ROOT = Path(__file__).resolve().parents[3]


# ----------------------------------------------------------------------------- mutations


@st.composite
def huge_safetensors_length(draw, data: bytes) -> bytes:
    """safetensors bytes whose 8-byte header length is replaced by a huge or random one."""
    n = draw(st.sampled_from([2**31, 2**40, 2**63, 2**64 - 1]) | st.integers(0, 2**64 - 1))
    return n.to_bytes(8, "little") + data[8:]


@contextlib.contextmanager
def no_unpickling():
    """Any attempt to unpickle (pickle or torch.load) fails the test."""
    def refuse(*_, **__):
        raise AssertionError("a reader tried to unpickle")

    saved = pickle.loads, pickle.load, pickle.Unpickler, torch.load
    pickle.loads = pickle.load = pickle.Unpickler = torch.load = refuse
    try:
        yield
    finally:
        pickle.loads, pickle.load, pickle.Unpickler, torch.load = saved


# ----------------------------------------------------------------------------- MCAP archives


@functools.cache
def clean_archive() -> tuple[bytes, tuple[str, ...]]:
    """(bytes of a real archive file written by ArchiveWriter with several chunks, scene ids in order)."""
    from magnified.io.archive import ArchiveWriter
    from magnified.io.rollout_example import example_rollout

    rollouts = [example_rollout(i, raster_px=64, num_agents=2) for i in range(8)]
    with tempfile.TemporaryDirectory() as tmp:
        with ArchiveWriter(tmp, {"fuzz": True}, chunk_size=4096, run="fuzz") as w:
            for r in rollouts:
                w.write([r])
        (path,) = w.files
        return path.read_bytes(), tuple(r.scene_id for r in rollouts)


def mcap_records(data: bytes) -> list[int]:
    """Byte offsets of the top-level records of an MCAP file (after the 8-byte magic): opcode, uint64 length."""
    offsets, at = [], 8
    while at + 9 <= len(data) - 8:
        offsets.append(at)
        at += 9 + int.from_bytes(data[at + 1:at + 9], "little")
    return offsets


@st.composite
def huge_mcap_length(draw, data: bytes) -> bytes:
    """`data` with one record's length (or the first uint64 inside it, e.g. a chunk's sizes) set huge."""
    at = draw(st.sampled_from(mcap_records(data))) + 1 + 8 * draw(st.integers(0, 1))
    n = draw(st.sampled_from([2**31 - 1, 2**32, 2**40, 2**63, 2**64 - 1]) | st.integers(0, 2**64 - 1))
    return data[:at] + n.to_bytes(8, "little") + data[at + 8:]


def _write(tmp_path_factory, name: str, data: bytes) -> Path:
    path = tmp_path_factory.mktemp("fuzz") / name
    path.write_bytes(data)
    return path


@pytest.mark.timeout(120)
@FUZZ
@given(data=st.deferred(lambda: mutated(clean_archive()[0]) | huge_mcap_length(clean_archive()[0])))
def test_mutated_archives_read_a_valid_prefix_or_raise_archive_error(tmp_path_factory, data):
    from magnified.io.archive import ArchiveError, iter_archive, summarize

    _, scene_ids = clean_archive()
    path = _write(tmp_path_factory, "rollouts-0000.mcap", data)
    with no_unpickling():
        got = [r.scene_id for r in iter_archive(path)]  # the lenient reader never raises
        assert all(s in scene_ids for s in got)
        try:
            strict = [r.scene_id for r in iter_archive(path, strict=True)]
            assert strict == got
        except ArchiveError as e:
            assert str(path) in str(e)
        summary = summarize(path)
        assert summary["files"] == [str(path)]
        assert sum(summary["actors"].values()) + summary["undecodable_rollouts"] <= len(scene_ids)


def test_archive_cut_at_every_chunk_boundary_keeps_the_chunks_before_it(tmp_path):
    """The control for the property above: truncation keeps a non-empty valid prefix once a chunk is whole."""
    from magnified.io.archive import iter_archive

    data, scene_ids = clean_archive()
    lengths = set()
    for cut in range(len(data) // 8, len(data), len(data) // 8):
        path = tmp_path / f"rollouts-{cut:06d}.mcap"
        path.write_bytes(data[:cut])
        got = [r.scene_id for r in iter_archive(path)]
        assert got == list(scene_ids[:len(got)])
        lengths.add(len(got))
    assert len(lengths) > 2 and max(lengths) > 0


# ----------------------------------------------------------------------------- checkpoints


@functools.cache
def clean_checkpoint() -> dict[str, bytes]:
    """{file name: bytes} of a real tiny checkpoint with optimizer state."""
    from magnified.io.checkpoint import save_checkpoint
    from magnified.config import load_config
    from magnified.policy.registry import build_policy
    from magnified.inputs.tokenizer import build_tokenizer

    cfg = load_config(ROOT / "configs" / "tiny.toml", ["model.d_model=16"])
    tokenizer = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tokenizer, device="cpu")
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    for p in policy.parameters():
        p.grad = torch.ones_like(p)
    optimizer.step()
    with tempfile.TemporaryDirectory() as tmp:
        d = save_checkpoint(Path(tmp) / "step_0000001", policy, tokenizer, cfg, {"step": 1}, optimizer=optimizer)
        return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


@st.composite
def damaged_checkpoint(draw) -> tuple[str, bytes]:
    """(file name, mutated bytes) for one file of the clean checkpoint."""
    files = clean_checkpoint()
    name = draw(st.sampled_from(sorted(files)))
    data = files[name]
    if name.endswith(".safetensors") and draw(st.integers(0, 4)) == 0:
        return name, draw(huge_safetensors_length(data))
    return name, draw(mutated(data, insert=name != "config.toml"))


def _load_all(d: Path) -> None:
    from magnified.io.checkpoint import load_optimizer_state
    from magnified.policy.loading import load_checkpoint

    loaded = load_checkpoint(d, device="cpu")
    policy, state = loaded.policy, loaded.state
    assert isinstance(state, dict)
    load_optimizer_state(d, torch.optim.AdamW(policy.parameters(), lr=1e-3))


@pytest.mark.timeout(180)
@FUZZ
@given(damage=damaged_checkpoint())
def test_mutated_checkpoints_load_or_raise_checkpoint_error_naming_the_file(tmp_path_factory, damage):
    from magnified.io.checkpoint import CheckpointError

    name, data = damage
    d = tmp_path_factory.mktemp("ckpt") / "step_0000001"
    d.mkdir()
    for file, clean in clean_checkpoint().items():
        (d / file).write_bytes(data if file == name else clean)
    with no_unpickling():
        try:
            _load_all(d)
        except CheckpointError as e:
            assert str(d) in str(e), e
    shutil.rmtree(d)


def test_the_clean_checkpoint_loads_and_a_pickle_is_refused(tmp_path):
    """The controls: unmutated it loads; a torch.save pickle in place of the weights is refused, not unpickled."""
    from magnified.io.checkpoint import CheckpointError

    d = tmp_path / "step_0000001"
    d.mkdir()
    for file, clean in clean_checkpoint().items():
        (d / file).write_bytes(clean)
    with no_unpickling():
        _load_all(d)
    torch.save({"w": torch.ones(3)}, d / "model.safetensors")
    with no_unpickling(), pytest.raises(CheckpointError, match="model.safetensors"):
        _load_all(d)


# ----------------------------------------------------------------------------- weight blobs


@functools.cache
def clean_blob() -> bytes:
    """A real pack_weights blob of a tiny policy."""
    from magnified.config import load_config
    from magnified.policy.registry import build_policy
    from magnified.inputs.tokenizer import build_tokenizer
    from magnified.io.weights import pack_weights

    cfg = load_config(ROOT / "configs" / "tiny.toml", ["model.d_model=16"])
    tokenizer = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    return pack_weights(build_policy(cfg, tokenizer, device="cpu"), tokenizer, cfg, version=3)


@pytest.mark.timeout(180)
@FUZZ
@given(blob=st.deferred(lambda: mutated(clean_blob()) | huge_safetensors_length(clean_blob())))
def test_mutated_weight_blobs_load_or_raise_weights_refused(blob):
    from magnified.io.weights import unpack_weights
    from magnified.policy.loading import policy_from_weights
    from magnified.io.weights_integrity import WeightsRefused, safetensors_header

    with no_unpickling():
        try:
            header = safetensors_header(blob)
        except WeightsRefused:
            return
        assert isinstance(header, dict)
        try:
            unpacked = unpack_weights(blob)
            state, version = unpacked.state, unpacked.version
            assert all(isinstance(t, torch.Tensor) for t in state.values()) and isinstance(version, int)
            policy_from_weights(blob, device="cpu")
        except WeightsRefused:
            pass


def test_weights_header_nesting_bomb_is_refused():
    """A header of deeply nested JSON must be refused, not blow the interpreter's recursion limit."""
    from magnified.io.weights_integrity import WeightsRefused, safetensors_header

    header = b"[" * 200_000 + b"]" * 200_000
    with pytest.raises(WeightsRefused):
        safetensors_header(len(header).to_bytes(8, "little") + header)
    meta = json.dumps({"__metadata__": {"format": "magnified-weights-1"}}).encode()
    assert safetensors_header(len(meta).to_bytes(8, "little") + meta)["__metadata__"]["format"]


# ----------------------------------------------------------------------------- a thousand files at once

FILE_FLOOD = 1_000


@functools.cache
def small_shard() -> tuple[bytes, tuple[int, ...]]:
    """(bytes, record offsets) of a real TFRecord shard of 3 small Scenario records (fast to decode)."""
    import numpy as np

    from sim.scenes.tfrecord import write_records
    from sim.scenes.womd import encode_scene
    from tests.sim.scenes.test_womd import random_scene

    rng = np.random.default_rng(0)
    records = [encode_scene(random_scene(rng, num_tracks=3, num_steps=11, scenario_id=f"small-{i}")) for i in range(3)]
    with tempfile.TemporaryDirectory() as tmp:
        offsets = write_records(Path(tmp) / "small.tfrecord", records)
        return (Path(tmp) / "small.tfrecord").read_bytes(), tuple(offsets)


@st.composite
def huge_record_length(draw, data: bytes, offsets: tuple[int, ...]) -> bytes:
    """A shard with one record's uint64 length set huge or random, its length CRC fixed up or not."""
    from sim.scenes.tfrecord import masked_crc32c

    at = draw(st.sampled_from(offsets))
    header = draw(st.sampled_from([2**32, 2**40, 2**63 - 1, 2**64 - 1]) | st.integers(0, 2**64 - 1)).to_bytes(8, "little")
    if draw(st.booleans()):  # consistent: only the size check stands between it and a huge read
        header += masked_crc32c(header).to_bytes(4, "little")
    return data[:at] + header + data[at + len(header):]


def _read_shard(path: Path) -> str:
    from sim.scenes.tfrecord import BadRecords, TFRecordError
    from sim.scenes.womd import ScenarioDecodeError, iter_scenes

    bad = BadRecords()
    skipped = list(iter_scenes(str(path), skip_bad=True, bad=bad))  # never raises
    assert len(skipped) <= 3 and all(str(path) in m for m in bad.messages)
    try:
        scenes = list(iter_scenes(str(path)))
    except (TFRecordError, ScenarioDecodeError) as e:
        assert str(path) in str(e), e
        return "refused"
    return "read" if len(scenes) == 3 else "valid prefix"


def _read_archive(path: Path) -> str:
    from magnified.io.archive import ArchiveError, iter_archive, summarize

    lenient = [r.scene_id for r in iter_archive(path)]  # never raises: the valid prefix
    summarize(path)
    try:
        strict = [r.scene_id for r in iter_archive(path, strict=True)]
    except ArchiveError as e:
        assert str(path) in str(e), e
        return "refused"
    assert strict == lenient
    return "read" if len(strict) == len(clean_archive()[1]) else "valid prefix"


def _load_checkpoint(d: Path, damage: tuple[str, bytes]) -> str:
    from magnified.io.checkpoint import CheckpointError
    from magnified.policy.loading import load_checkpoint

    for file, clean in clean_checkpoint().items():
        (d / file).write_bytes(damage[1] if file == damage[0] else clean)
    try:
        load_checkpoint(d, device="cpu")
    except CheckpointError as e:  # the project's own error: nothing else may escape
        assert str(d) in str(e), e
        return "refused"
    return "loaded"


@pytest.mark.timeout(300)
def test_a_thousand_mutated_files_are_read_or_refused(tmp_path):
    """Hypothesis picks the kind and the damage of 1,000 files: TFRecord shards of Scenarios (sim.scenes.tfrecord,
    sim.scenes.womd), MCAP archives (magnified.io.archive), checkpoints (magnified.policy.loading). Each reads
    (whole or its valid prefix) or raises its reader's own error naming the file; nothing else escapes."""
    from tests.fuzzing import for_each_example

    shard, offsets = small_shard()
    archive = clean_archive()[0]
    ckpt = tmp_path / "step_0000001"
    ckpt.mkdir()
    files = st.one_of(
        mutated(shard).map(lambda d: ("tfrecord", d)), huge_record_length(shard, offsets).map(lambda d: ("tfrecord", d)),
        mutated(archive).map(lambda d: ("mcap", d)), huge_mcap_length(archive).map(lambda d: ("mcap", d)),
        damaged_checkpoint().map(lambda d: ("checkpoint", d)))
    outcomes: Counter = Counter()

    def check(example) -> None:
        kind, damage = example
        with no_unpickling():
            if kind == "checkpoint":
                outcome = _load_checkpoint(ckpt, damage)
            else:
                path = tmp_path / ("scenes.tfrecord" if kind == "tfrecord" else "rollouts-0000.mcap")
                path.write_bytes(damage)
                outcome = (_read_shard if kind == "tfrecord" else _read_archive)(path)
        outcomes[kind, outcome] += 1

    examples = for_each_example(files, FILE_FLOOD, check)
    by_kind = Counter()
    for (kind, _), n in outcomes.items():
        by_kind[kind] += n
    print(f"\nfuzz files: {examples} mutated files: " + ", ".join(
        f"{kind} {by_kind[kind]} (" + ", ".join(f"{o} {n}" for (k, o), n in sorted(outcomes.items()) if k == kind) + ")"
        for kind in ("tfrecord", "mcap", "checkpoint")))
    assert examples == FILE_FLOOD == sum(outcomes.values())
    assert all(by_kind[kind] >= FILE_FLOOD // 10 for kind in ("tfrecord", "mcap", "checkpoint")), by_kind
    assert all(outcomes[kind, "refused"] > 0 for kind in by_kind), outcomes  # the readers did refuse
