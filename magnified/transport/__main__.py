"""`python -m magnified.transport router|runs`: a Zenoh router for several machines, or the runs with a live learner."""
from __future__ import annotations

import argparse
import sys
import logging
import signal
import threading

from magnified.config import add_config_args, config_from_args
from magnified.errors import add_debug_flag, run_command
from magnified.transport.session import find_learner_runs, open_session

log = logging.getLogger("magnified.transport")


def main(argv: list[str] | None = None) -> int:
    """`python -m magnified.transport router|runs`: run a Zenoh router, or list the runs with a live learner."""
    parser = argparse.ArgumentParser(prog="python -m magnified.transport", description=main.__doc__)
    parser.add_argument("command", choices=("router", "runs"))
    add_config_args(parser)
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    cfg = config_from_args(args).transport
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", datefmt="%H:%M:%S")
    if args.command == "runs":
        with open_session(cfg, "actor") as session:
            print("\n".join(find_learner_runs(session)) or "no live learner")
        return 0
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(cfg, "router"):
        log.info("zenoh router listening on %s (Ctrl-C stops it)", ", ".join(cfg.listen))
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
