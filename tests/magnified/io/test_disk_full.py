"""A disk that fills up under a checkpoint or the MCAP archive, for real: a file size limit (EFBIG), and a small
tmpfs in a user namespace (ENOSPC). The error names the path and the cause; what was saved before stays."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.processes import ROOT, TINY, env

# The writer runs in a child process, so the limit or the mount never touches the test process.
# "fsize": RLIMIT_FSIZE (any user): a write past `room` bytes in one file fails with EFBIG (SIGXFSZ ignored).
# "full": the run directory is a small tmpfs; a ballast file fills it up to `room` bytes (ENOSPC).
CHILD = r"""
import json, os, resource, signal, sys
from pathlib import Path

kind, fault, run, room = sys.argv[1], sys.argv[2], Path(sys.argv[3]), int(sys.argv[4])
ballast = run / "ballast"


def fill_up():
    if fault == "fsize":
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (room, resource.RLIM_INFINITY))
        return
    with open(ballast, "wb", buffering=0) as f:  # unbuffered: nothing left to flush (and fail) on close
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass
    os.truncate(ballast, max(0, ballast.stat().st_size - room))


def make_room():
    if fault == "fsize":
        resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    else:
        ballast.unlink()


def checkpoint():
    import torch
    from magnified.io.checkpoint import CheckpointError, checkpoint_dir, latest_checkpoint, save_checkpoint
    from magnified.policy.loading import load_checkpoint
    from magnified.config import load_config
    from magnified.policy.registry import build_policy
    from magnified.inputs.tokenizer import build_tokenizer

    cfg = load_config(os.environ["TINY"])
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu")
    opt = torch.optim.AdamW(policy.parameters())
    save_checkpoint(checkpoint_dir(run, 1), policy, tok, cfg, {"step": 1}, optimizer=opt)
    first = {k: v.clone() for k, v in policy.state_dict().items()}
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(1.0)
    fill_up()
    try:
        save_checkpoint(checkpoint_dir(run, 2), policy, tok, cfg, {"step": 2}, optimizer=opt)
        error = None
    except CheckpointError as e:
        error = str(e)
    make_room()
    latest = latest_checkpoint(run)
    loaded = load_checkpoint(latest, device="cpu")
    loaded, state = loaded.policy, loaded.state
    return {"error": error, "entries": sorted(os.listdir(run / "checkpoints")), "latest": latest.name,
            "loaded_step": state["step"],
            "loaded_is_step_1": all(torch.equal(v, first[k]) for k, v in loaded.state_dict().items())}


def archive():
    from magnified.io.archive import ArchiveError, ArchiveWriter, iter_archive
    from magnified.io.rollout_example import example_rollout

    rollouts = (example_rollout(i, actor_id="a", policy_version=i, num_agents=3) for i in range(10**6))
    w = ArchiveWriter(run, {"rl": {}}, max_bytes=60_000, chunk_size=4096)
    while not w.files:  # one complete file before the disk fills up
        w.write([next(rollouts)])
    fill_up()
    try:
        for _ in range(1000):
            w.write([next(rollouts)])
            w.flush()
        error = None
    except ArchiveError as e:
        error = str(e)
    make_room()
    w.write([next(rollouts)])  # goes on in a new file once there is room again
    w.close()
    files = sorted(p.name for p in (run / "rollouts").iterdir())
    return {"error": error, "files": files,
            "complete": [len(list(iter_archive(run / "rollouts" / f, strict=True))) for f in w.files],
            "cut_short": len(list(iter_archive(run / "rollouts" / "rollouts-0001.mcap.part")))}


print(json.dumps({"checkpoint": checkpoint, "archive": archive}[kind]()))
"""


def can_mount_tmpfs(tmp_path) -> bool:
    """Whether an unprivileged user namespace may mount a tmpfs here."""
    try:
        return subprocess.run(["unshare", "-r", "-m", "mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(tmp_path)],
                              capture_output=True, timeout=30).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def run_child(kind: str, fault: str, tmp_path: Path, room: int) -> tuple[Path, dict]:
    """Run the writer for `kind` under `fault` with `room` bytes left in a fresh tmp_path/run; (that
    run directory, the child's JSON report). Skips the tmpfs fault where it cannot be mounted."""
    if fault == "full" and not can_mount_tmpfs(tmp_path):
        pytest.skip("no unprivileged tmpfs mount (user namespaces disabled)")
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cmd = [sys.executable, "-c", CHILD, kind, fault, str(run_dir), str(room)]
    if fault == "full":  # the mount lives as long as the child's namespace
        cmd = ["unshare", "-r", "-m", "sh", "-c", 'mount -t tmpfs -o size=2m tmpfs "$1" && shift && exec "$@"',
               "sh", str(run_dir), *cmd]
    done = subprocess.run(cmd, env=dict(env(), TINY=TINY), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    return run_dir, json.loads(done.stdout.strip().splitlines()[-1])


FAULTS = [pytest.param("fsize", r"file too large", id="file_size_limit"),
          pytest.param("full", r"no space left on the device", id="tmpfs_full")]


@pytest.mark.parametrize("fault, says", FAULTS)
def test_checkpoint_on_a_full_disk(tmp_path, fault, says):
    run_dir, report = run_child("checkpoint", fault, tmp_path, room=64 * 1024)
    assert report["error"] is not None, "saving with no room must fail"
    assert str(run_dir / "checkpoints" / "step_0000002") in report["error"] and says in report["error"]
    assert report["entries"] == ["step_0000001"], "no half-written checkpoint directory is left"
    assert report["latest"] == "step_0000001" and report["loaded_step"] == 1
    assert report["loaded_is_step_1"], "the previous checkpoint is intact"


@pytest.mark.parametrize("fault, says", FAULTS)
def test_archive_on_a_full_disk(tmp_path, fault, says):
    run_dir, report = run_child("archive", fault, tmp_path, room=30_000)
    assert report["error"] is not None, "writing with no room must fail"
    assert str(run_dir / "rollouts" / "rollouts-0001.mcap.part") in report["error"] and says in report["error"]
    assert report["files"] == ["rollouts-0000.mcap", "rollouts-0001.mcap.part", "rollouts-0002.mcap"]
    first, after = report["complete"]
    assert first > 0 and after == 1, "the file finished before stays whole; writing goes on once there is room"
    assert report["cut_short"] > 0, "the file the disk filled under keeps its complete chunks"
