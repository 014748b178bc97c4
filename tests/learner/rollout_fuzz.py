"""Bad messages for the rollouts topic: a seeded generator of ten structured kinds, and Hypothesis's own.

`bad_messages` cycles through FUZZ_KINDS, each with the rejection reason it must get. `message_strategy` is
Hypothesis-driven: its random bytes, its byte edits (flips, cuts, inserts) of valid messages, and the structured
kinds with Hypothesis choosing kind and seed. `hypothesis_messages` draws until it has N distinct messages that
the learner's own decoder rejects (an edit can leave a message valid: those are counted, not sent).
"""
from __future__ import annotations

import math
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from hypothesis import strategies as st

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from magnified.io.rollout import RolloutLimits, decode_from_key, encode_png, messages  # noqa: E402
from magnified.io.rollout_example import example_rollout
from tests.fuzzing import for_each_example  # noqa: E402

FUZZ_ACTOR = "fuzz-0"
FUZZ_KINDS = ("random_bytes", "truncated", "wrong_schema", "nonfinite", "huge_length", "token_out_of_vocab",
              "length_mismatch", "oversized_raster", "empty", "wrong_run")
HYPOTHESIS_KINDS = ("hypothesis_bytes", "hypothesis_mutation")


# ----------------------------------------------------------------------------- the seeded generator


@dataclass(frozen=True)
class FuzzTarget:
    """Whom the bad messages are aimed at: the learner's run, the sender's key and the learner's limits."""

    run: str
    actor_id: str
    limits: RolloutLimits


@dataclass(frozen=True)
class BadMessage:
    """One payload for magnified/<run>/rollouts/<actor_id>; `reason` is the rejection it must get (None: any)."""

    kind: str
    payload: bytes
    reason: str | None


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _floats(msg, name: str) -> np.ndarray:
    return np.frombuffer(getattr(msg, name), "<f4").copy()


def _ints(msg, name: str) -> np.ndarray:
    return np.frombuffer(getattr(msg, name), "<i4").copy()


def _batch(msg) -> bytes:
    batch = messages()["magnified.RolloutBatch"]()
    batch.rollouts.add().CopyFrom(msg)
    return batch.SerializeToString()


def _random_bytes(m, rng, t):
    data = bytearray(rng.bytes(int(rng.integers(1, 2048))))
    if data[0] == 0x0A:  # read as one Rollout, never as a batch of several (one message, one count)
        data[0] = 0x0B
    return bytes(data), None


def _truncated(m, rng, t):
    if rng.random() < 0.5:  # a RolloutBatch cut anywhere: its one length-delimited entry is always incomplete
        whole = _batch(m)
        return whole[:int(rng.integers(0, len(whole)))], "decode"
    whole = m.SerializeToString()  # a Rollout cut inside its PNG bytes
    start = whole.index(m.raster_png)
    return whole[:int(rng.integers(start, start + len(m.raster_png)))], "decode"


def _wrong_schema(m, rng, t):
    m.schema_version = int(rng.choice([0, 6, 7, 255, 2**32 - 1]))  # none of READABLE_VERSIONS (1, ..., 5)
    return m.SerializeToString(), "schema_version"


def _nonfinite(m, rng, t):
    value = float(rng.choice([math.nan, math.inf, -math.inf]))
    name = str(rng.choice(["sample_logprobs", "token_rewards", "waypoints", "ego_box", "agent_boxes",
                           "reward_terms"]))
    if name == "reward_terms":
        m.reward_terms["overlap"] = value
    else:
        values = _floats(m, name)
        values[rng.integers(values.size)] = value
        setattr(m, name, values.tobytes())
    return m.SerializeToString(), "nonfinite"


def _huge_length(m, rng, t):
    huge = int(rng.choice([2**31, 2**32 + 7, 2**40, 2**62]))
    variant = int(rng.integers(5))
    if variant == 0:  # a batch entry declaring more bytes than follow
        return b"\x0a" + _varint(huge) + m.SerializeToString()[:int(rng.integers(0, 64))], "decode"
    if variant == 1:  # raster_png (field 10, length-delimited) declaring more bytes than follow
        m.ClearField("raster_png")
        return m.SerializeToString() + b"\x52" + _varint(huge) + rng.bytes(int(rng.integers(0, 100))), "decode"
    field = ("num_waypoints", "num_agents", "raster_height")[variant - 2]  # a declared count beyond the limits
    setattr(m, field, int(rng.choice([100_000, 2**31, 2**32 - 1])))
    return m.SerializeToString(), "oversized"


def _token_out_of_vocab(m, rng, t):
    vocab = t.limits.vocab_size
    name = str(rng.choice(["prompt_ids", "output_ids"]))
    ids = _ints(m, name)
    ids[rng.integers(ids.size)] = int(rng.choice([vocab, vocab + int(rng.integers(1, 10**6)), -1, -2**31,
                                                  2**31 - 1]))
    setattr(m, name, ids.tobytes())
    return m.SerializeToString(), "token_out_of_vocab"


def _length_mismatch(m, rng, t):
    variant = int(rng.integers(8))
    if variant == 0:
        m.sample_logprobs = m.sample_logprobs[:-4]
    elif variant == 1:
        m.token_rewards = m.token_rewards[:-4]
    elif variant == 2:
        m.output_ids = m.output_ids + b"\x00\x00\x00\x00"
    elif variant == 3:
        m.output_ids = m.output_ids + b"\x00"  # not a whole int32
    elif variant == 4:
        m.num_waypoints += int(rng.choice([-1, 1]))
    elif variant == 5:
        m.num_agents += 1
    elif variant == 6:
        m.offroad = m.offroad[:-1]
    else:  # the PNG is not the declared size
        m.raster_height -= 1
    return m.SerializeToString(), "length_mismatch"


def _oversized_raster(m, rng, t):
    px = t.limits.max_raster_px
    variant = int(rng.integers(3))
    if variant == 0:  # a real, larger PNG that honestly declares its size
        side = px * int(rng.integers(2, 5))
        m.raster_png = encode_png(rng.integers(0, 256, (side, side, 3), dtype=np.uint8))
        m.raster_height = m.raster_width = side
    elif variant == 1:  # a declared size beyond the limit
        m.raster_width = int(rng.integers(px + 1, 2**32))
    else:  # more PNG bytes than any raster of the declared size needs
        m.raster_png = rng.bytes(3 * m.raster_height * m.raster_width + 2**20 + int(rng.integers(1, 1000)))
    return m.SerializeToString(), "oversized"


def _empty(m, rng, t):
    return b"", "decode"


def _wrong_run(m, rng, t):
    if rng.random() < 0.5:
        m.run = str(rng.choice(["", "other-run", t.run + "x"]))
    else:
        m.actor_id = str(rng.choice(["someone-else", t.actor_id + "-spoofed"]))
    return (_batch(m) if rng.random() < 0.5 else m.SerializeToString()), "key_mismatch"


_MAKERS: dict[str, Callable] = {"random_bytes": _random_bytes, "truncated": _truncated, "wrong_schema": _wrong_schema,
                                "nonfinite": _nonfinite, "huge_length": _huge_length,
                                "token_out_of_vocab": _token_out_of_vocab, "length_mismatch": _length_mismatch,
                                "oversized_raster": _oversized_raster, "empty": _empty, "wrong_run": _wrong_run}


def valid_bases(target: FuzzTarget, count: int = 8) -> list:
    """Valid magnified.Rollout messages from `target`'s own key, within its limits (what the mutations start from)."""
    lim = target.limits
    bases = []
    for seed in range(count):
        msg = example_rollout(seed, run=target.run, actor_id=target.actor_id, raster_px=lim.max_raster_px,
                              num_tokens=min(40, lim.max_output_tokens), prompt_tokens=min(100, lim.max_prompt_tokens),
                              num_waypoints=min(8, lim.max_waypoints - 1), vocab_size=lim.vocab_size).to_proto()
        msg.created_unix_ns = 1_700_000_000 * 10**9 + seed  # fixed, so the same seed gives the same bytes
        bases.append(msg)
    return bases


def bad_messages(n: int, target: FuzzTarget, seed: int = 0) -> Iterator[BadMessage]:
    """`n` bad messages for `target`, cycling through FUZZ_KINDS; the same seed gives the same bytes."""
    rng = np.random.default_rng(seed)
    bases = valid_bases(target)
    cls = messages()["magnified.Rollout"]
    for i in range(n):
        kind = FUZZ_KINDS[i % len(FUZZ_KINDS)]
        msg = cls()
        msg.CopyFrom(bases[int(rng.integers(len(bases)))])
        payload, reason = _MAKERS[kind](msg, rng, target)
        yield BadMessage(kind, payload, reason)


def tiny_target(vocab_size: int, run: str = "rlft") -> FuzzTarget:
    """The limits a learner running configs/tiny.toml applies, as learner/rlft.py derives them."""
    from magnified.config import load_config

    cfg = load_config(ROOT / "configs" / "tiny.toml")
    return FuzzTarget(run, FUZZ_ACTOR, RolloutLimits.from_config(cfg, vocab_size))


def builtin_vocab_size() -> int:
    from magnified.inputs.tokenizer import BuiltinTokenizer

    return BuiltinTokenizer().vocab_size


# ----------------------------------------------------------------------------- Hypothesis-driven


@dataclass(frozen=True)
class Edit:
    """A byte-level edit Hypothesis draws: flips (offset, xor), a cut, or an insert; offsets are taken modulo the
    message length, so one edit applies to every valid base message."""

    kind: str
    flips: tuple[tuple[int, int], ...] = ()
    at: int = 0
    data: bytes = b""

    def apply(self, message: bytes) -> bytes:
        buf = bytearray(message)
        if self.kind == "flip":
            for offset, xor in self.flips:
                buf[offset % len(buf)] ^= xor
        elif self.kind == "truncate":
            del buf[self.at % len(buf):]
        else:
            at = self.at % (len(buf) + 1)
            buf[at:at] = self.data
        return bytes(buf)


_OFFSET = st.integers(0, 2**20)
EDITS = st.one_of(
    st.builds(Edit, st.just("flip"), st.lists(st.tuples(_OFFSET, st.integers(1, 255)), min_size=1, max_size=4).map(tuple)),
    st.builds(Edit, st.just("truncate"), at=_OFFSET),
    st.builds(Edit, st.just("insert"), at=_OFFSET, data=st.binary(min_size=1, max_size=64)))


def message_strategy(target: FuzzTarget) -> st.SearchStrategy[list[BadMessage]]:
    """One Hypothesis example gives a few bad messages: up to 8 random byte strings; or a byte edit applied to
    each valid base message; or a structured kind (Hypothesis picks kind and seed) applied to each base."""
    bases = valid_bases(target)
    wire = [b.SerializeToString() for b in bases]
    random = st.lists(st.binary(max_size=4096), min_size=1, max_size=8).map(
        lambda blobs: [BadMessage("hypothesis_bytes", b, None) for b in blobs])
    edited = EDITS.map(lambda e: [BadMessage("hypothesis_mutation", e.apply(w), None) for w in wire])
    structured = st.builds(lambda kind, seed: [_structured(kind, b, seed + i, target) for i, b in enumerate(bases)],
                           st.sampled_from(FUZZ_KINDS), st.integers(0, 2**32 - 1))
    return st.one_of(edited, random, structured)


def _structured(kind: str, base, seed: int, target: FuzzTarget) -> BadMessage:
    msg = messages()["magnified.Rollout"]()
    msg.CopyFrom(base)
    payload, reason = _MAKERS[kind](msg, np.random.default_rng(seed), target)
    return BadMessage(kind, payload, reason)


@dataclass(frozen=True)
class FuzzDraw:
    """`messages` the decoder rejects (each with its expected rejection counts), how many drawn ones stayed
    valid, how many repeated an earlier one (neither kind is kept)."""

    messages: list[tuple[BadMessage, Counter]]
    still_valid: int
    repeated: int


def hypothesis_messages(n: int, target: FuzzTarget) -> FuzzDraw:
    """The first `n` distinct Hypothesis-drawn messages that `target`'s decoder rejects (the same every run)."""
    kept: list[tuple[BadMessage, Counter]] = []
    seen: set[bytes] = set()
    tally = Counter()

    def keep(drawn: list[BadMessage]) -> None:
        for msg in drawn:
            if len(kept) == n:
                return
            if msg.payload in seen:
                tally["repeated"] += 1
                continue
            seen.add(msg.payload)
            accepted, rejected = decode_from_key(msg.payload, target.limits, target.run, target.actor_id)
            if accepted:  # an edit that left a valid rollout: not a bad message
                tally["still_valid"] += 1
                continue
            assert sum(rejected.values()) >= 1, msg.kind  # refused, so counted
            assert msg.reason is None or set(rejected) == {msg.reason}, (msg.kind, rejected)
            kept.append((msg, rejected))

    examples = for_each_example(message_strategy(target), n // 4 + 50, keep)  # about 5 messages an example
    assert len(kept) == n, f"only {len(kept)} bad messages from {examples} Hypothesis examples ({tally})"
    return FuzzDraw(kept, tally["still_valid"], tally["repeated"])
