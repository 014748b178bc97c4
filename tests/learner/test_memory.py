"""The learner must not keep memory for every actor that came and went (the soak's RSS target, issue 9).

Zenoh on one host passes messages over 3 KB through the sender's shared-memory pool; the receiver maps that
pool (16 MiB) and a 1.25 MiB metadata segment and never unmaps them, even after the sender is gone
(eclipse-zenoh/zenoh#2787). With actors sending that way the learner grew ~18 MiB per restarted actor.
"""
from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from magnified.config import load_config
from experiments.launch import child_env, free_port
from magnified.transport.session import zenoh_config

ROOT = Path(__file__).resolve().parents[2]
RUN = "memtest"

# One actor generation: an actor session that sends rollout batches of ~12 KB (well over Zenoh's 3 KB
# shared-memory threshold), reports each send, then waits to be killed.
ACTOR = r"""
import dataclasses, sys, time
from magnified.config import load_config
from magnified.io.rollout import encode_rollouts
from magnified.io.rollout_example import example_rollout
from magnified.transport.endpoints import ActorEndpoint
from magnified.transport.session import open_session
port, actor_id, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
ep = [f"tcp/127.0.0.1:{port}"]
cfg = dataclasses.replace(load_config(sys.argv[4]).transport, listen=ep, connect=ep)
with open_session(cfg, "actor") as session, ActorEndpoint(session, sys.argv[5], actor_id) as endpoint:
    endpoint.wait_for_learner(60)
    batch = [example_rollout(i, run=sys.argv[5], actor_id=actor_id) for i in range(4)]
    print("payload", len(encode_rollouts(batch)), flush=True)
    for _ in range(count):
        endpoint.send_rollouts(batch)
    print("sent", flush=True)
    time.sleep(600)
"""


def _shm_mappings() -> set[str]:
    """Paths of the Zenoh shared-memory segments this process has mapped."""
    return {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines() if ".zenoh" in line}


def _transport(port: int):
    ep = [f"tcp/127.0.0.1:{port}"]
    return dataclasses.replace(load_config(ROOT / "configs" / "tiny.toml").transport, listen=ep, connect=ep)


def test_actor_sessions_do_not_send_through_shared_memory():
    cfg = _transport(free_port())
    assert zenoh_config(cfg, "actor").get_json("transport/shared_memory/transport_optimization/enabled") == "false"


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc/self/maps (Linux)")
def test_learner_maps_nothing_per_killed_actor():
    from magnified.io.rollout import RolloutLimits
    from magnified.transport.endpoints import LearnerEndpoint
    from magnified.transport.session import open_session

    port, per_actor, generations = free_port(), 20, 4
    with open_session(_transport(port), "learner") as session, \
            LearnerEndpoint(session, RUN, limits=RolloutLimits(), queue_size=8) as endpoint:
        before, mapped = _shm_mappings(), []  # the learner's shared-memory mappings, then after each generation
        for g in range(generations):
            actor = subprocess.Popen([sys.executable, "-c", ACTOR, str(port), f"actor{g}", str(per_actor),
                                      str(ROOT / "configs" / "tiny.toml"), RUN], cwd=ROOT, env=child_env("1"),
                                     stdout=subprocess.PIPE, text=True, start_new_session=True)
            try:
                size = int(actor.stdout.readline().split()[1])
                assert size > 3072, "the batches must be large enough for Zenoh's shared-memory path"
                assert actor.stdout.readline().strip() == "sent"
                want = (g + 1) * per_actor
                deadline = time.monotonic() + 30
                while endpoint.stats().messages < want and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert endpoint.stats().messages == want, "every batch reached the learner"
            finally:
                os.killpg(actor.pid, signal.SIGKILL)
                actor.wait()
            mapped.append(_shm_mappings())
    assert endpoint.stats().accepted == generations * per_actor * 4
    # Before the fix each killed actor left its 16 MiB pool and its metadata segment mapped in the learner
    # (2 per generation). One segment may appear once, at a varying moment: the learner's own pool, which Zenoh
    # sets up lazily (seen in about one run in three). So: at most one new segment over all the generations.
    grown = mapped[-1] - before
    assert len(grown) <= 1, f"the learner still maps segments of killed actors: {sorted(grown)}"
