"""Helpers for starting this project's commands as child processes on one machine (tests, benchmarks,
the soak script): a free loopback port, the transport overrides that put a learner and its actors on
it, and a child environment that finds the package and runs single-threaded BLAS."""
from __future__ import annotations

import os
import socket
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_args(port: int) -> list[str]:
    """`--set` overrides that make a learner listen on, and actors connect to, tcp/127.0.0.1:port."""
    ep = f'["tcp/127.0.0.1:{port}"]'
    return ["--set", f"transport.listen={ep}", "--set", f"transport.connect={ep}"]


def child_env(threads: str | None = None) -> dict:
    """os.environ with the repository on PYTHONPATH, unbuffered output, and OMP_NUM_THREADS = threads
    (default: the caller's OMP_NUM_THREADS, else 1): several processes share the cores."""
    e = dict(os.environ, OMP_NUM_THREADS=threads or os.environ.get("OMP_NUM_THREADS", "1"), PYTHONUNBUFFERED="1")
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e
