"""A bare Zenoh peer for tests that play a stranger or a misbehaving client of the loopback learner.

No project config, no credentials, nothing but zenoh: child processes import it cheaply
(`python -c` with cwd = the repository root).
"""
from __future__ import annotations

import json
import time


def open_bare_peer(port: int):
    """A Zenoh peer session connected to tcp/127.0.0.1:PORT, multicast scouting off."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def wait_for_learner(session, run: str, timeout: float) -> None:
    """Return once run's learner is live (its liveliness token), else fail after timeout [s]."""
    deadline = time.monotonic() + timeout
    while not list(session.liveliness().get(f"magnified/{run}/learner", timeout=1.0)):
        assert time.monotonic() < deadline, "no learner"
        time.sleep(0.2)
