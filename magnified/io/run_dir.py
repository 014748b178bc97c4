"""A run directory: its layout (RUN/checkpoints/step_NNNNNNN; the newest finished one) and a learner's claim on
it, an exclusive OS lock taken before anything is written, with the rules for starting over (`--overwrite` moves
the old run aside) or going on (`--resume` needs a checkpoint). Light on purpose (no torch): a second learner on a
live run is refused before the heavy imports."""
from __future__ import annotations

import fcntl
import os
import re
import sys
import time
from pathlib import Path

from magnified.errors import MagnifiedError

LOCK_FILE = ".lock"  # RUN/.lock: holds the pid of the learner that has the run; flock'ed while it lives
STEP_DIR = re.compile(r"^step_(\d{7,})$")
MANIFEST = "manifest.json"  # {"sha256": {file name: hex digest}}, written last: a checkpoint without one is unfinished


class RunDirError(MagnifiedError, RuntimeError):
    """A run directory cannot be used as asked; the message names it."""


class RunDirBusy(RunDirError):
    """Another live process holds the run directory."""


def checkpoint_dir(run_dir: str | Path, step: int) -> Path:
    """RUN/checkpoints/step_NNNNNNN."""
    return Path(run_dir) / "checkpoints" / f"step_{int(step):07d}"


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The finished checkpoint (one with a manifest) with the highest step under RUN/checkpoints, or None.
    Temp dirs are ignored; a newer step directory without a manifest is skipped with a warning on stderr."""
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return None
    steps = sorted(((int(m.group(1)), p) for p in root.iterdir() if (m := STEP_DIR.match(p.name)) and p.is_dir()),
                   reverse=True)
    for _, p in steps:
        if (p / MANIFEST).is_file():
            return p
        print(f"warning: skipping {p}: unfinished checkpoint (no {MANIFEST})", file=sys.stderr)
    return None


class RunLock:
    """The open, flock'ed RUN/.lock; the OS releases it when the process dies, however it dies."""

    def __init__(self, run_dir: Path, fd: int):
        self.run_dir, self._fd = run_dir, fd

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)  # closing drops the flock
            self._fd = -1


def lock_run_dir(run_dir: str | Path) -> RunLock:
    """Take RUN/.lock (creating RUN); RunDirBusy naming the holder's pid at once if a live process has it.
    A second learner changes nothing in the run: the lock file is opened without truncation and only
    written once the lock is held."""
    run = Path(run_dir)
    if run.exists() and not run.is_dir():
        raise RunDirError(f"run directory {run} is a file, not a directory")
    run.mkdir(parents=True, exist_ok=True)
    fd = os.open(run / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
        os.close(fd)
        raise RunDirBusy(f"run directory {run} is in use by another learner (pid {holder}); stop it or pick "
                         f"another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return RunLock(run, fd)


def move_aside(run_dir: Path) -> Path:
    """Move everything in RUN but its lock to a new sibling RUN.old-YYYYmmdd-HHMMSS[-N]; returns it."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = run_dir.with_name(f"{run_dir.name}.old-{stamp}")
    n = 1
    while target.exists():
        target, n = run_dir.with_name(f"{run_dir.name}.old-{stamp}-{n}"), n + 1
    target.mkdir()
    for entry in run_dir.iterdir():
        if entry.name != LOCK_FILE:
            os.replace(entry, target / entry.name)
    return target


def claim_run_dir(run_dir: str | Path, resume: bool, overwrite: bool) -> RunLock:
    """Lock RUN for this learner, then check how it starts:
    - `resume` needs a checkpoint in RUN;
    - a fresh start (no `resume`) refuses a RUN that already has checkpoints, unless `overwrite`, which
      moves the old run aside first (it is never mixed with the new one)."""
    lock = lock_run_dir(run_dir)
    run = lock.run_dir
    try:
        if resume and overwrite:
            raise RunDirError("--resume and --overwrite contradict each other: pick one")
        if resume and latest_checkpoint(run) is None:
            raise RunDirError(f"--resume: no checkpoint under {run / 'checkpoints'}; run without --resume to start")
        if not resume and latest_checkpoint(run) is not None and not overwrite:
            raise RunDirError(f"{run} already holds a run with checkpoints: add --resume to go on with it, "
                                  f"or --overwrite to move it aside and start over")
        if overwrite and any(e.name != LOCK_FILE for e in run.iterdir()):
            moved = move_aside(run)
            print(f"--overwrite: moved the old run to {moved}", flush=True)
    except BaseException:
        lock.release()
        raise
    return lock
