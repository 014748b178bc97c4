"""Every command, given bad input, answers with one `error:` line and exit code 2, never a traceback; and
no command damages a run directory that is in use or already holds a run."""
from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from actors.__main__ import main as actors_main
from learner.__main__ import main as learner_main
from magnified.errors import run_command
from sim.closed_loop_eval import main as eval_main
from sim.compare import main as compare_main
from sim.make_scenes import main as make_scenes_main
from sim.scenes.cli import main as scenes_main
from tests.processes import ROOT, TINY, env, free_port, start_learner, stop, transport_args, wait_for

PY = sys.executable


@pytest.fixture(scope="module")
def run(tiny_run, tmp_path_factory):
    """(root, a finished SFT checkpoint) plus bad files beside them: root links the shared tiny run's scenes and
    SFT run, which stay as they are."""
    shared, ckpt = tiny_run
    root = tmp_path_factory.mktemp("bad")
    for name in ("train", "eval", "sft"):
        (root / name).symlink_to(shared / name, target_is_directory=True)
    (root / "junk.tfrecord").write_bytes(b"garbage, not a TFRecord file")
    shard = sorted((root / "train").iterdir())[0]
    (root / "cut.tfrecord").write_bytes(shard.read_bytes()[:300])
    (root / "afile").write_text("a file where a directory belongs")
    no_tok = root / "no_tokenizer"
    shutil.copytree(ckpt, no_tok)
    (no_tok / "tokenizer.json").unlink()
    bad_header = root / "bad_header"
    shutil.copytree(ckpt, bad_header)
    (bad_header / "model.safetensors").write_bytes(b"\xff\xff\xff\xff\xff\xff\xff\x7f{")
    return root, ckpt


def one_error_line(cmd: list[str], timeout: float = 120) -> str:
    """Run cmd; assert exit code 2, no traceback and exactly one `error:` line; return that line."""
    done = subprocess.run(cmd, env=env(), cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    out = done.stdout + done.stderr
    errors = [line for line in out.splitlines() if line.startswith("error:")]
    assert done.returncode == 2 and "Traceback" not in out and len(errors) == 1, (done.returncode, out[-3000:])
    return errors[0]


def learner(*args: str) -> list[str]:
    return [PY, "-m", "learner", "--config", TINY, *args]


COMMANDS = {"learner": learner_main, "actors": actors_main, "sim.closed_loop_eval": eval_main,
            "sim.scenes": scenes_main, "sim.compare": compare_main, "sim.make_scenes": make_scenes_main}


def one_error_line_in_process(cmd: list[str], capsys) -> str:
    """The same check as one_error_line, running the command's main in this process (no interpreter start)."""
    assert cmd[:2] == [PY, "-m"]
    capsys.readouterr()
    rc = run_command(COMMANDS[cmd[2]], cmd[3:])
    out = capsys.readouterr()
    text = out.out + out.err
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert rc == 2 and "Traceback" not in text and len(errors) == 1, (rc, text[-3000:])
    return errors[0]


def evaluate(policy, scenes, out, *args: str) -> list[str]:
    return [PY, "-m", "sim.closed_loop_eval", "--config", TINY, "--policy", str(policy), "--scenes", str(scenes),
            "--out", str(out), "--num-scenes", "2", *args]


CASES = {  # name: (command from (root, checkpoint), what the error line must contain)
    "corrupt shard, learner": (lambda r, c: learner("--stage", "sft", "--scenes", str(r / "junk.tfrecord"), "--out",
                                                    str(r / "x"), "--max-steps", "1"), "junk.tfrecord: record at byte offset 0"),
    "truncated shard, learner": (lambda r, c: learner("--stage", "sft", "--scenes", str(r / "cut.tfrecord"), "--out",
                                                      str(r / "x"), "--max-steps", "1"), "cut.tfrecord: record at byte offset 0"),
    "truncated shard, evaluator": (lambda r, c: evaluate(c, r / "cut.tfrecord", r / "e"), "cut.tfrecord"),
    "missing --init": (lambda r, c: learner("--serial", "--init", str(r / "nowhere"), "--scenes", str(r / "train"),
                                            "--out", str(r / "x"), "--max-steps", "1"), "nowhere does not exist"),
    "--init without tokenizer.json": (lambda r, c: learner("--serial", "--init", str(r / "no_tokenizer"), "--scenes",
                                                           str(r / "train"), "--out", str(r / "x")), "tokenizer.json"),
    "--init with a bad header": (lambda r, c: learner("--serial", "--init", str(r / "bad_header"), "--scenes",
                                                      str(r / "train"), "--out", str(r / "x")), "model.safetensors"),
    "evaluator, a bad header": (lambda r, c: evaluate(r / "bad_header", r / "eval", r / "e"), "model.safetensors"),
    "output path is a file": (lambda r, c: learner("--stage", "sft", "--scenes", str(r / "train"), "--out",
                                                   str(r / "afile")), "afile is a file"),
    "unknown backend": (lambda r, c: learner("--stage", "sft", "--set", "model.backend=xyz", "--scenes",
                                             str(r / "train"), "--out", str(r / "x")), "unknown model.backend 'xyz'"),
    "sft.batch_size=0": (lambda r, c: learner("--stage", "sft", "--set", "sft.batch_size=0"), "sft.batch_size must be >= 1"),
    "sft.steps=-3": (lambda r, c: learner("--stage", "sft", "--set", "sft.steps=-3"), "sft.steps must be >= 1"),
    "rl.alpha=nan": (lambda r, c: learner("--set", "rl.alpha=nan"), "rl.alpha must be a finite number"),
    "rl.alpha=-1": (lambda r, c: learner("--set", "rl.alpha=-1"), "rl.alpha must be >= 0"),
    "actors, unknown key": (lambda r, c: [PY, "-m", "actors", "--config", TINY, "--set", "foo.bar=1"], "unknown config key 'foo'"),
    "actors --n 0": (lambda r, c: [PY, "-m", "actors", "--config", TINY, "--n", "0"], "--n 0"),
    "actors, a bad glob": (lambda r, c: [PY, "-m", "actors", "--config", TINY, "--scenes", str(r / "none*")], "none*"),
    "actors, no learner": (lambda r, c: [PY, "-m", "actors", "--config", TINY, "--n", "1", "--scenes", str(r / "train"),
                                         *transport_args(free_port()), "--set", "actor.connect_timeout_s=2"],
                           "connecting to tcp/127.0.0.1:"),
    "RLFT --resume with nothing": (lambda r, c: learner("--serial", "--resume", "--scenes", str(r / "train"), "--out",
                                                        str(r / "empty_run")), "--resume: no checkpoint"),
    "fresh SFT over a run": (lambda r, c: learner("--stage", "sft", "--scenes", str(r / "train"), "--out", str(r / "sft")),
                             "already holds a run with checkpoints"),
    "--skip-bad keeps nothing": (lambda r, c: [PY, "-m", "sim.scenes", "info", "--skip-bad", str(r / "junk.tfrecord")],
                                 "kept 0 scenes"),
    "compare, missing dirs": (lambda r, c: [PY, "-m", "sim.compare", str(r / "no_a"), str(r / "no_b")], "no_a"),
    "make_scenes, bad value": (lambda r, c: [PY, "-m", "sim.make_scenes", "--set", "data.scenes_per_shard=0", "--out",
                                             str(r / "s")], "data.scenes_per_shard must be >= 1"),
}


IN_A_PROCESS = ("actors, no learner", "corrupt shard, learner")  # the rest run in-process, to save interpreter starts


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_gives_one_error_line(run, case, capsys):
    root, ckpt = run
    make, expected = CASES[case]
    if case in IN_A_PROCESS:  # actor children report to their parent; and one learner as a real process
        assert expected in one_error_line(make(root, ckpt))
    else:
        assert expected in one_error_line_in_process(make(root, ckpt), capsys)


def test_a_flipped_byte_in_a_checkpoint_is_refused_by_learner_and_evaluator(run, tmp_path, capsys):
    root, ckpt = run
    for name in ("model.safetensors", "config.toml", "tokenizer.json"):
        damaged = tmp_path / name
        shutil.copytree(ckpt, damaged)
        data = bytearray((damaged / name).read_bytes())
        data[-20] ^= 0x04
        (damaged / name).write_bytes(bytes(data))
        line = one_error_line_in_process(learner("--serial", "--init", str(damaged), "--scenes", str(root / "train"),
                                                 "--out", str(tmp_path / f"r-{name}"), "--max-steps", "1"), capsys)
        assert f"{damaged / name}: sha256 differs" in line
        line = one_error_line_in_process(evaluate(damaged, root / "eval", tmp_path / "e"), capsys)
        assert f"{damaged / name}: sha256 differs" in line


def wait_listening(learner_proc, out: Path | None = None) -> None:
    def ready() -> bool:
        assert learner_proc.poll() is None, learner_proc.output()[-3000:]
        return "listening" in learner_proc.output() and (out is None or (out / "config.json").is_file())
    try:
        wait_for(ready, 120, "the first learner")
    except BaseException:
        print(learner_proc.output()[-3000:])
        raise


def digest(run_dir: Path) -> dict[str, str]:
    return {str(p.relative_to(run_dir)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def test_a_second_learner_on_a_live_run_fails_at_once_and_changes_nothing(run, tmp_path):
    root, ckpt = run
    out, port = tmp_path / "live", free_port()
    first = start_learner(root, ckpt, out, port, 50)  # waits for actors that never come
    try:
        wait_listening(first, out)
        before = digest(out)
        t0 = time.monotonic()
        line = one_error_line(learner("--init", str(ckpt), "--out", str(out), *transport_args(free_port())))
        took = time.monotonic() - t0
        assert f"pid {first.pid}" in line and "in use by another learner" in line
        light = subprocess.run([PY, "-c", "import sys, learner.__main__; print('torch' in sys.modules)"], env=env(),
                               cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert light.stdout.strip() == "False", "the claim must come before torch loads (a second learner fails at once)"
        assert digest(out) == before
        assert first.poll() is None, "the first learner must keep running"
        print(f"second learner refused in {took:.1f} s (the interpreter's start included)")
    finally:
        stop(first)


def test_a_port_in_use_is_one_line(run, tmp_path):
    root, ckpt = run
    port = free_port()
    first = start_learner(root, ckpt, tmp_path / "a", port, 50)
    try:
        wait_listening(first)
        line = one_error_line(learner("--init", str(ckpt), "--out", str(tmp_path / "b"), *transport_args(port)))
        assert f"127.0.0.1:{port}" in line
    finally:
        stop(first)


def test_overwrite_moves_the_old_run_aside_and_debug_shows_the_traceback(run, tmp_path):
    root, ckpt = run
    out = tmp_path / "sft"
    shutil.copytree(root / "sft", out)
    old = {name: sha for name, sha in digest(out).items() if name != ".lock"}  # the lock stays with the directory
    done = subprocess.run(learner("--stage", "sft", "--scenes", str(root / "train"), "--eval-scenes", str(root / "eval"),
                                  "--out", str(out), "--max-steps", "1", "--overwrite"),
                          env=env(), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    (aside,) = tmp_path.glob("sft.old-*")
    assert digest(aside) == old  # the old run, whole and apart
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["step_0000001"]
    debug = subprocess.run(learner("--set", "rl.alpha=nan", "--debug"), env=env(), cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "ConfigError" in debug.stderr


def test_scenes_take_several_paths(run, tmp_path):
    root, _ = run
    (shard,) = sorted((root / "train").iterdir())[:1]
    copy = tmp_path / "copy.tfrecord"
    shutil.copy(shard, copy)
    done = subprocess.run([PY, "-m", "sim.scenes", "info", str(shard), str(copy), "--json"], env=env(), cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    one = subprocess.run([PY, "-m", "sim.scenes", "info", str(shard), "--json"], env=env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert done.stdout.count("scenario_id") == 2 * one.stdout.count("scenario_id") > 0
