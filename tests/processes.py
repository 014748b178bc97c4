"""Helpers for tests that run real learner and actor processes over loopback Zenoh."""
from __future__ import annotations

import codecs
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from magnified.io.checkpoint import latest_checkpoint
from experiments.launch import child_env, free_port, loopback_args  # noqa: F401  (re-exported to tests)

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "configs" / "tiny.toml")
# MAGNIFIED_SLOW=1: the long versions of the tests that have a short default (more kills, longer waits, more
# examples); the short ones check the same things once.
LONG = os.environ.get("MAGNIFIED_SLOW", "") not in ("", "0")


def env() -> dict:
    return child_env("1")


transport_args = loopback_args


def make_pki(directory: Path) -> dict[str, str]:
    """A self-signed CA, one certificate for localhost/127.0.0.1 signed by it, and a credentials file of users
    learner, actor-a, actor-b, viewer (passwords lpw, apw, bpw, vpw); skips the test without openssl.
    Returns the paths: ca, cert, key, users."""
    if subprocess.run(["openssl", "version"], capture_output=True, check=False).returncode != 0:
        pytest.skip("openssl is not available to make test certificates")
    (directory / "san.cnf").write_text("[req]\ndistinguished_name = dn\n[dn]\n[ext]\n"
                                       "subjectAltName = DNS:localhost, IP:127.0.0.1\nbasicConstraints = CA:FALSE\n"
                                       "extendedKeyUsage = serverAuth, clientAuth\n")
    steps = [["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
              "-subj", "/CN=magnified-test-ca"],
             ["req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr", "-subj", "/CN=localhost"],
             ["x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
              "node.pem", "-days", "2", "-extfile", "san.cnf", "-extensions", "ext"]]
    for step in steps:
        subprocess.run(["openssl", *step], cwd=directory, check=True, capture_output=True)
    (directory / "users.txt").write_text("learner:lpw\nactor-a:apw\nactor-b:bpw\nviewer:vpw\n")
    return {k: str(directory / name) for k, name in
            (("ca", "ca.pem"), ("cert", "node.pem"), ("key", "node.key"), ("users", "users.txt"))}


def make_tiny_run(root: Path) -> tuple[Path, Path]:
    """Tiny train/eval scenes and a 2-step SFT checkpoint under root; returns (root, the checkpoint)."""
    for split, n, seed in (("train", 12, 1), ("eval", 4, 2)):
        subprocess.run([sys.executable, "-m", "sim.make_scenes", "--config", TINY, "--out", str(root / split),
                        "--num-scenes", str(n), "--seed", str(seed)], check=True, env=env(), cwd=ROOT,
                       capture_output=True)
    subprocess.run([sys.executable, "-m", "learner", "--stage", "sft", "--config", TINY, "--scenes",
                    str(root / "train" / "*"), "--eval-scenes", str(root / "eval" / "*"), "--out", str(root / "sft"),
                    "--max-steps", "2"], check=True, env=env(), cwd=ROOT, capture_output=True)
    return root, latest_checkpoint(root / "sft")


class Drained(subprocess.Popen):
    """A process whose output (stdout and stderr together) is read in a thread as it comes: a full pipe would
    block its writes (a learner's progress bar fills 64 KiB in about half a minute), which looks like a hang."""

    def __init__(self, cmd: list[str], **kwargs):
        super().__init__(cmd, env=env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         **kwargs)
        self._chunks: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        # read1 returns what is there (a text-mode read(n) would wait for n characters), so output() is current.
        decoder = codecs.getincrementaldecoder("utf-8")("replace")
        for chunk in iter(lambda: self.stdout.buffer.read1(4096), b""):
            self._chunks.append(decoder.decode(chunk))
        self._chunks.append(decoder.decode(b"", final=True))

    def output(self) -> str:
        """Everything it wrote so far (all of it once it has exited)."""
        if self.poll() is not None:
            self._reader.join(timeout=10)
        return "".join(self._chunks)


def start_learner(root, init, out, port, steps, *extra) -> Drained:
    return Drained([sys.executable, "-m", "learner", "--stage", "rlft", "--config", TINY, *transport_args(port),
                    "--init", str(init), "--out", str(out), "--max-steps", str(steps), *extra])


def start_actors(root, port, n=2, *extra, new_session: bool = False) -> Drained:
    """`python -m actors --n N`; new_session puts it and its actor children in a process group of their own."""
    return Drained([sys.executable, "-m", "actors", "--n", str(n), "--config", TINY, *transport_args(port),
                    "--scenes", str(root / "train" / "*"), *extra], start_new_session=new_session)


def actor_children(proc: subprocess.Popen) -> list[psutil.Process]:
    """The actor processes a `python -m actors` started (multiprocessing's resource tracker left out)."""
    return [c for c in psutil.Process(proc.pid).children()
            if "resource_tracker" not in " ".join(c.cmdline())]


def finish(proc: Drained, timeout: float) -> str:
    """Wait for a process started by start_learner/start_actors to exit; its whole output."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"process did not finish in {timeout} s:\n{proc.output()[-4000:]}")
    return proc.output()


def stop(proc: Drained) -> str:
    """Kill a process and its children if it still runs; its whole output."""
    if proc.poll() is None:
        for child in psutil.Process(proc.pid).children(recursive=True):
            child.kill()
        proc.kill()
    proc.wait()
    return proc.output()


def wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


def read_progress(run_dir: Path) -> list[dict]:
    """The learner's per-step lines of RUN/progress.jsonl (a line being written is left out)."""
    path = Path(run_dir) / "progress.jsonl"
    if not path.is_file():
        return []
    text = path.read_text()
    complete = text[: text.rfind("\n") + 1]
    return [json.loads(line) for line in complete.splitlines() if line]


def last_step(run_dir: Path) -> int:
    """The newest step in RUN/progress.jsonl (0 before the first)."""
    progress = read_progress(run_dir)
    return progress[-1]["step"] if progress else 0
