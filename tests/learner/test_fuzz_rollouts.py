"""Fuzzing the rollouts topic: 10,000+ generated bad messages, in process and against a real learner process.

`bad_messages` is the seeded generator (reusable: the publisher below is this file run as a script,
`python test_fuzz_rollouts.py publish PORT RUN N VOCAB`). Each message it yields must be rejected by the
learner with exactly one count, under the reason it names (None: any reason).
"""
from __future__ import annotations

import ast
import json
import math
import re
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from magnified.io.rollout import (REJECT_REASONS, RolloutLimits, decode_from_key, encode_png,  # noqa: E402
                               example_rollout, messages)

NUM_MESSAGES = 10_000
FUZZ_ACTOR = "fuzz-0"
FUZZ_KINDS = ("random_bytes", "truncated", "wrong_schema", "nonfinite", "huge_length", "token_out_of_vocab",
              "length_mismatch", "oversized_raster", "empty", "wrong_run")


# ----------------------------------------------------------------------------- the generator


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
    m.schema_version = int(rng.choice([0, 4, 5, 255, 2**32 - 1]))  # none of READABLE_VERSIONS (1, 2, 3)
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


# ----------------------------------------------------------------------------- in process


def test_every_generated_message_is_rejected_with_one_reason():
    target = tiny_target(builtin_vocab_size())
    for base in valid_bases(target):  # the control: unmutated, each is accepted (so the rejections mean something)
        accepted, rejected = decode_from_key(base.SerializeToString(), target.limits, target.run, target.actor_id)
        assert len(accepted) == 1 and not rejected
    kinds, reasons = Counter(), Counter()
    for msg in bad_messages(NUM_MESSAGES, target, seed=1):
        accepted, rejected = decode_from_key(msg.payload, target.limits, target.run, target.actor_id)
        assert not accepted, msg.kind
        assert sum(rejected.values()) == 1, (msg.kind, rejected)
        (reason,) = rejected
        assert reason in REJECT_REASONS
        assert msg.reason is None or reason == msg.reason, (msg.kind, reason, msg.reason)
        kinds[msg.kind] += 1
        reasons[reason] += 1
    assert sum(kinds.values()) == NUM_MESSAGES and set(kinds) == set(FUZZ_KINDS)
    assert min(kinds.values()) >= NUM_MESSAGES // len(FUZZ_KINDS)
    assert set(reasons) == set(REJECT_REASONS), reasons  # every rejection path was taken


def test_the_generator_is_reproducible():
    target = tiny_target(builtin_vocab_size())
    first = [m.payload for m in bad_messages(200, target, seed=5)]
    assert first == [m.payload for m in bad_messages(200, target, seed=5)]
    assert first != [m.payload for m in bad_messages(200, target, seed=6)]


# ----------------------------------------------------------------------------- against a real learner process

# tiny_run is the shared module fixture: tiny scenes and a tiny SFT checkpoint.
from test_rlft_processes import (finish, free_port, start_actors, start_learner, stop,  # noqa: E402
                                 tiny_run)  # noqa: F401
from tests.bare_peer import open_bare_peer  # noqa: E402
from tests.processes import Drained, wait_for  # noqa: E402

MAX_STEPS = 24  # the 10,000 messages take about 5 steps of a loaded 2-core machine; the rest is margin
RSS_GROWTH_LIMIT = 200 * 2**20  # [bytes]


class RssPeak:
    """Samples a process's resident set size in a thread; `.peak` is the largest seen [bytes]."""

    def __init__(self, pid: int, every_s: float = 0.05):
        import psutil

        self._proc, self._every_s = psutil.Process(pid), every_s
        self.start = self.peak = self._proc.memory_info().rss
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._done.wait(self._every_s):
            self.peak = max(self.peak, self._proc.memory_info().rss)

    def stop(self) -> int:
        self._done.set()
        self._thread.join()
        return self.peak


@pytest.mark.slow  # about a minute with its fixture
def test_learner_rejects_and_counts_fuzz_while_an_actor_trains_it(tiny_run, tmp_path):
    from magnified.io.checkpoint import latest_checkpoint, read_state
    from magnified.inputs.tokenizer import load_tokenizer

    root, init = tiny_run
    port, out = free_port(), tmp_path / "rlft"
    vocab = load_tokenizer(init).vocab_size
    learner = start_learner(root, init, out, port, MAX_STEPS)
    actors = start_actors(root, port, 1)
    publisher = Drained([sys.executable, __file__, "publish", str(port), out.name, str(NUM_MESSAGES), str(vocab)])
    try:
        wait_for(lambda: '"started"' in publisher.output() or publisher.poll() is not None, 240,
                 "the fuzz publisher to see training under way")
        assert '"started"' in publisher.output(), f"the fuzz publisher did not start:\n{publisher.output()[-3000:]}"
        rss = RssPeak(learner.pid)
        events = [json.loads(line) for line in finish(publisher, 240).splitlines() if line.startswith("{")]
        started, report = events[0], events[-1]
        peak = rss.stop()
        assert publisher.returncode == 0
        log = finish(learner, 240)
        assert learner.returncode == 0, log[-3000:]
        finish(actors, 60)
    finally:
        stop(publisher), stop(learner), stop(actors)
    print(f"fuzz: sent {report['sent']} while the learner went from step {started['step']} to "
          f"{report['last_step']}; learner RSS {rss.start / 2**20:.0f} -> peak {peak / 2**20:.0f} MB")
    assert report["sent"] == NUM_MESSAGES
    assert report["last_step"] < MAX_STEPS, "the learner finished before the fuzz did; raise MAX_STEPS"
    rejected = ast.literal_eval(re.search(r"rejected messages: (\{.*?\});", log).group(1))
    assert sum(rejected.values()) == NUM_MESSAGES, rejected  # every bad message rejected and counted once
    assert rejected == report["expected"]  # ... under the reason the in-process decoder gives
    assert read_state(latest_checkpoint(out))["step"] == MAX_STEPS, "training went on to --max-steps"
    assert peak - rss.start < RSS_GROWTH_LIMIT, f"learner RSS grew {(peak - rss.start) / 2**20:.0f} MB"


# ----------------------------------------------------------------------------- the publisher process


def _learner_steps(session, run: str) -> Callable[[], int]:
    """Follow the learner's status puts; returns a function giving the latest step seen (-1 before any)."""
    latest = {"step": -1}

    def on_status(sample) -> None:
        try:
            latest["step"] = int(json.loads(sample.payload.to_bytes())["step"])
        except (ValueError, KeyError, TypeError):
            pass

    session.declare_subscriber(f"magnified/{run}/learner", on_status)
    return lambda: latest["step"]


def publish(port: int, run: str, n: int, vocab_size: int, wait_s: float = 180.0) -> None:
    """Once the learner has trained a step, put `n` bad messages on its rollouts topic (BLOCK, RELIABLE)."""
    import zenoh

    target = tiny_target(vocab_size, run)
    payloads = list(bad_messages(n, target, seed=2))
    expected = Counter()
    for msg in payloads:
        expected.update(decode_from_key(msg.payload, target.limits, run, target.actor_id)[1])
    with open_bare_peer(port) as session:
        step = _learner_steps(session, run)
        pub = session.declare_publisher(f"magnified/{run}/rollouts/{target.actor_id}",
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        deadline = time.monotonic() + wait_s
        while step() < 1:
            if time.monotonic() > deadline:
                raise SystemExit("the learner never trained a step")
            time.sleep(0.05)
        print(json.dumps({"event": "started", "step": step()}), flush=True)
        for msg in payloads:
            pub.put(msg.payload)
        last_step = step()
        time.sleep(1.0)  # let the session deliver before it closes
    print(json.dumps({"event": "done", "sent": len(payloads), "last_step": last_step,
                      "expected": dict(expected)}), flush=True)


if __name__ == "__main__":
    _, command, port_arg, run_arg, n_arg, vocab_arg = sys.argv
    assert command == "publish", command
    publish(int(port_arg), run_arg, int(n_arg), int(vocab_arg))
