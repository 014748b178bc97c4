"""Fuzzing the rollouts topic: 10,000 bad messages in process, and 10,000 Hypothesis-drawn ones at a real learner.

The generators are in rollout_fuzz.py. The publisher below is this file run as a script
(`python test_fuzz_rollouts.py publish PORT RUN N VOCAB BEFORE_STEPS`): it draws its messages with Hypothesis,
lets the learner train BEFORE_STEPS steps, floods its rollouts topic, and reports what the learner must count.
"""
from __future__ import annotations

import ast
import json
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable

import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from magnified.io.rollout import REJECT_REASONS, decode_from_key  # noqa: E402
from rollout_fuzz import (FUZZ_KINDS, HYPOTHESIS_KINDS, bad_messages, builtin_vocab_size,  # noqa: E402
                          hypothesis_messages, tiny_target, valid_bases)

NUM_MESSAGES = 10_000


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


def test_the_generators_are_reproducible():
    target = tiny_target(builtin_vocab_size())
    first = [m.payload for m in bad_messages(200, target, seed=5)]
    assert first == [m.payload for m in bad_messages(200, target, seed=5)]
    assert first != [m.payload for m in bad_messages(200, target, seed=6)]
    drawn = hypothesis_messages(300, target)  # derandomized: the same draw every run
    assert [m.payload for m, _ in drawn.messages] == [m.payload for m, _ in hypothesis_messages(300, target).messages]
    kinds = {m.kind for m, _ in drawn.messages}
    assert set(HYPOTHESIS_KINDS) <= kinds and kinds & set(FUZZ_KINDS), kinds


# ----------------------------------------------------------------------------- against a real learner process

from test_rlft_processes import finish, free_port, start_actors, start_learner, stop  # noqa: E402
from tests.bare_peer import open_bare_peer  # noqa: E402
from tests.processes import Drained, read_progress, wait_for  # noqa: E402

WINDOW_STEPS = 8  # learner steps timed before the flood and after it has been counted
MIN_RATIO = 0.5  # the step rate after the flood, as a fraction of before, that a window must keep
AFTER_WINDOWS = 3  # windows timed after the flood: a burst of a neighbour's load slows one, a degraded learner all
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


def _events(output: str) -> dict[str, dict]:
    return {e["event"]: e for e in (json.loads(line) for line in output.splitlines() if line.startswith('{"event"'))}


def _counted_at(progress: list[dict], total: int) -> int | None:
    """The first step whose progress line has all `total` rejections counted (None: not yet)."""
    return next((p["step"] for p in progress if sum(p["rejected"].values()) >= total), None)


def step_durations(progress: list[dict], first: int, last: int) -> list[float]:
    """The wall-clock durations [s] of steps first+1 .. last, from the learner's progress lines."""
    t = {p["step"]: p["unix_s"] for p in progress}
    return [t[s] - t[s - 1] for s in range(first + 1, last + 1)]


def steps_per_s(durations: list[float]) -> float:
    """A window's step rate: 1 / its median step duration (one step slowed by a neighbour's burst moves it little)."""
    return 1.0 / statistics.median(durations)


def ratio_of(after: list[float], before: list[float]) -> float:
    """The step rate of window `after` as a fraction of window `before`'s."""
    return steps_per_s(after) / steps_per_s(before)


@pytest.mark.slow  # about 60 s with its fixture on a loaded 2-core machine
@pytest.mark.timeout(600)
def test_learner_counts_a_hypothesis_flood_and_keeps_its_step_rate(tiny_run, tmp_path):
    """10,000 Hypothesis-drawn bad messages at a learner an actor keeps training: each is counted under the reason
    the decoder gives, memory stays bounded, and once all are counted the step rate (1 / median step time over
    WINDOW_STEPS steps) is back to at least MIN_RATIO of the rate before the flood within AFTER_WINDOWS windows."""
    from magnified.io.checkpoint import latest_checkpoint, read_state
    from magnified.inputs.tokenizer import load_tokenizer

    root, init = tiny_run
    port, out = free_port(), tmp_path / "rlft"
    vocab = load_tokenizer(init).vocab_size
    publisher = Drained([sys.executable, __file__, "publish", str(port), out.name, str(NUM_MESSAGES), str(vocab),
                         str(WINDOW_STEPS)], stdin=subprocess.PIPE)
    learner = start_learner(root, init, out, port, 100_000, "--set", "rl.ckpt_every=100000")
    actors = None
    try:  # the actor starts once the messages are drawn: till then the learner waits, and drawing has the CPU
        wait_for(lambda: "drawn" in _events(publisher.output()) or publisher.poll() is not None, 300,
                 "the fuzz publisher to draw its messages")
        actors = start_actors(root, port, 1)
        wait_for(lambda: "flood" in _events(publisher.output()) or publisher.poll() is not None, 300,
                 "the fuzz publisher to time the learner")
        assert "flood" in _events(publisher.output()), f"no flood:\n{publisher.output()[-3000:]}"
        rss = RssPeak(learner.pid)
        wait_for(lambda: "sent" in _events(publisher.output()) or publisher.poll() is not None, 300,
                 "the fuzz publisher to send its messages")
        assert "sent" in _events(publisher.output()), f"not sent:\n{publisher.output()[-3000:]}"
        report = _events(publisher.output())["sent"]
        total = sum(report["expected"].values())
        wait_for(lambda: _counted_at(read_progress(out), total) is not None, 240, f"all {total} rejections counted")
        publisher.stdin.write("close\n")
        publisher.stdin.flush()
        assert "done" in _events(finish(publisher, 60)) and publisher.returncode == 0, publisher.output()[-3000:]
        events = _events(publisher.output())
        ready, flood = events["ready"]["step"], events["flood"]["step"]
        counted = _counted_at(read_progress(out), total)
        before = step_durations(read_progress(out), ready, flood)
        afters = []  # the next windows, until one keeps half the rate: a degraded learner stays slow in all
        while len(afters) < AFTER_WINDOWS and (not afters or ratio_of(afters[-1], before) < MIN_RATIO):
            end = counted + (len(afters) + 1) * WINDOW_STEPS
            wait_for(lambda: read_progress(out)[-1]["step"] >= end, 240, f"learner step {end}")
            afters.append(step_durations(read_progress(out), end - WINDOW_STEPS, end))
        peak = rss.stop()
        learner.send_signal(signal.SIGTERM)
        log = finish(learner, 120)
        assert learner.returncode == 0, log[-3000:]
        finish(actors, 60)
    finally:
        stop(publisher), stop(learner)
        if actors is not None:
            stop(actors)
    progress = read_progress(out)
    ratios = [ratio_of(after, before) for after in afters]
    rejected = ast.literal_eval(re.search(r"rejected messages: (\{.*?\});", log).group(1))
    print(f"\nfuzz rollouts: {report['sent']} Hypothesis-drawn bad messages sent at the learner ({report['kinds']}); "
          f"{report['still_valid']} more drawn stayed valid and {report['repeated']} repeated one: not sent")
    print(f"fuzz rollouts: learner rejected {sum(rejected.values())} ({rejected}); expected {report['expected']}")
    print(f"fuzz rollouts: step rate (1 / median step time) {steps_per_s(before):.2f} steps/s over steps "
          f"{ready}..{flood} before the flood; after all was counted at step {counted}, windows of {WINDOW_STEPS} "
          f"steps at " + ", ".join(f"{steps_per_s(a):.2f}" for a in afters) + " steps/s: ratio "
          + ", ".join(f"{r:.2f}" for r in ratios) + f"; learner RSS {rss.start / 2**20:.0f} -> peak {peak / 2**20:.0f} MB")
    print("fuzz rollouts: step durations [s] before " + " ".join(f"{d:.2f}" for d in before) + "; after "
          + "; ".join(" ".join(f"{d:.2f}" for d in a) for a in afters))
    assert report["sent"] == NUM_MESSAGES and set(HYPOTHESIS_KINDS) <= set(report["kinds"])
    assert set(report["expected"]) == set(REJECT_REASONS), "every rejection path taken"
    assert rejected == report["expected"], "every bad message counted, under the reason the decoder gives"
    assert total >= NUM_MESSAGES  # at least one count each (a batch counts each of its entries)
    assert flood - ready >= WINDOW_STEPS and counted > flood
    assert max(ratios) >= MIN_RATIO, f"the step rate after the flood stayed at {ratios} of before"
    assert read_state(latest_checkpoint(out))["step"] == progress[-1]["step"], "training went on to the end"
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


def _wait_until(step: Callable[[], int], at_least: int, wait_s: float) -> int:
    deadline = time.monotonic() + wait_s
    while step() < at_least:
        if time.monotonic() > deadline:
            raise SystemExit(f"the learner never reached step {at_least} (at {step()})")
        time.sleep(0.02)
    return step()


def publish(port: int, run: str, n: int, vocab_size: int, before_steps: int, wait_s: float = 240.0) -> None:
    """Draw `n` bad messages; once the learner has trained `before_steps` steps after that, put them on its
    rollouts topic (BLOCK, RELIABLE), and keep the session open until a line comes on stdin. Events: drawn, ready
    (the learner trains), flood (sending), sent (with the expected counts), done (closed)."""
    import zenoh

    target = tiny_target(vocab_size, run)
    drawn = hypothesis_messages(n, target)
    expected = sum((counts for _, counts in drawn.messages), Counter())
    print(json.dumps({"event": "drawn"}), flush=True)
    with open_bare_peer(port) as session:
        step = _learner_steps(session, run)
        pub = session.declare_publisher(f"magnified/{run}/rollouts/{target.actor_id}",
                                        congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        ready = _wait_until(step, 1, wait_s)
        print(json.dumps({"event": "ready", "step": ready}), flush=True)
        flood = _wait_until(step, ready + before_steps, wait_s)
        print(json.dumps({"event": "flood", "step": flood}), flush=True)
        for msg, _ in drawn.messages:
            pub.put(msg.payload)
        print(json.dumps({"event": "sent", "sent": len(drawn.messages), "last_step": step(),
                          "expected": dict(expected), "still_valid": drawn.still_valid, "repeated": drawn.repeated,
                          "kinds": dict(Counter(m.kind for m, _ in drawn.messages))}), flush=True)
        # put() returns once a message is queued, not delivered: closing now would drop what a slow learner has not
        # read yet. The session stays open until the test has seen every message counted (a line on stdin).
        sys.stdin.readline()
    print(json.dumps({"event": "done"}), flush=True)


if __name__ == "__main__":
    _, command, port_arg, run_arg, n_arg, vocab_arg, before_arg = sys.argv
    assert command == "publish", command
    publish(int(port_arg), run_arg, int(n_arg), int(vocab_arg), int(before_arg))
