"""Fault injection with real processes over loopback Zenoh: a hung actor, random actor kills, a learner crash."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import torch
from safetensors import safe_open
from safetensors.torch import load_file

from magnified.io.archive import archive_files, iter_archive
from magnified.io.checkpoint import OPTIMIZER_META, checkpoint_dir, latest_checkpoint, read_state
from magnified.config import load_config
from tests.processes import (LONG, ROOT, TINY, actor_children, env, finish, free_port, last_step, read_progress,
                             start_actors, start_learner, stop, wait_for)

RUN = "rlft"  # the run name: the basename of the learner's --out
MAX_LAG = load_config(TINY).rl.max_policy_lag


def steps_per_s(run_dir, start_unix_s: float, end_unix_s: float) -> float:
    """The learner's training steps per second between two wall-clock times, from RUN/progress.jsonl."""
    steps = [p["step"] for p in read_progress(run_dir) if start_unix_s <= p["unix_s"] < end_unix_s]
    return len(steps) / (end_unix_s - start_unix_s)


def actor_pid(rollout) -> int:
    """The pid of the actor process that made a rollout (its actor id is actor<index>-<pid>)."""
    return int(rollout.actor_id.rsplit("-", 1)[1])


def only_child(actors: subprocess.Popen) -> int:
    """The pid of the one actor process a `python -m actors --n 1` started."""
    found: list = []

    def one() -> bool:
        assert actors.poll() is None, f"the actor launcher exited ({actors.returncode}):\n{actors.output()[-3000:]}"
        found[:] = actor_children(actors)  # one listing, read once: a second one may differ
        return len(found) == 1

    wait_for(one, 60, "the actor process")
    return found[0].pid


def archived_pids(run_dir) -> set[int]:
    return {actor_pid(r) for r in iter_archive(run_dir / "rollouts")}


def assert_steps_and_versions_climb(progress: list[dict]) -> None:
    """One learner run's progress lines: every step once, in order, and a new policy version at each."""
    steps, versions = [p["step"] for p in progress], [p["policy_version"] for p in progress]
    assert steps == list(range(steps[0], steps[0] + len(steps))), "a step was skipped or repeated"
    assert all(b > a for a, b in zip(versions, versions[1:])), f"policy versions went backwards: {versions}"


def assert_actor_versions_climb(rollouts) -> None:
    """Each actor's rollouts, in training order, never carry an older policy version than before."""
    latest: dict[str, int] = {}
    for r in rollouts:
        assert r.policy_version >= latest.get(r.actor_id, 0), f"{r.actor_id} went back to {r.policy_version}"
        latest[r.actor_id] = r.policy_version


def single_actor(root, port, seed: int, *extra) -> subprocess.Popen:
    """One actor process in a process group of its own, so it can be stopped or killed as a whole."""
    return start_actors(root, port, 1, "--set", f"actor.seed={seed}", "--set", "actor.connect_timeout_s=120",
                        *extra, new_session=True)


def test_hung_actor_does_not_stall_training(tiny_run, tmp_path):
    """SIGSTOP one of two actors (and a peer with weight queries it never reads) for 12 s: the learner keeps
    at least half its step rate; after SIGCONT the actor pulls new weights and its rollouts are trained on."""
    root, init = tiny_run
    port = free_port()
    out = tmp_path / RUN
    learner = start_learner(root, init, out, port, 100_000, "--set", "rl.min_actors=2", "--set", "rl.ckpt_every=10000")
    healthy, hung = single_actor(root, port, 11), single_actor(root, port, 22)
    puller = None
    try:
        wait_for(lambda: last_step(out) >= 10, 120, "10 learner steps")
        hung_pid = only_child(hung)
        t0 = time.time()
        time.sleep(6)
        t1 = time.time()
        os.killpg(hung.pid, signal.SIGSTOP)
        puller = subprocess.Popen([sys.executable, "-c", STUCK_PULLER, str(port), RUN], env=env(), cwd=ROOT)
        time.sleep(12)
        t2 = time.time()
        stopped_at_version = read_progress(out)[-1]["policy_version"]
        os.killpg(hung.pid, signal.SIGCONT)
        before, during = steps_per_s(out, t0, t1), steps_per_s(out, t1, t2)
        assert during >= 0.5 * before, f"{during:.2f} steps/s with a hung actor, {before:.2f} before"
        assert puller.poll() is None, "the puller was stopped with its weight queries pending"

        def hung_actor_back() -> bool:
            return any(actor_pid(r) == hung_pid and r.policy_version > stopped_at_version
                       for r in iter_archive(out / "rollouts"))

        try:
            wait_for(hung_actor_back, 60, "rollouts of the hung actor made with weights pulled after SIGCONT")
        except BaseException:
            for name, proc in (("learner", learner), ("healthy actor", healthy), ("hung actor", hung)):
                print(f"{name} output:\n", stop(proc).replace("\r", "\n")[-3000:])
            raise
        learner.send_signal(signal.SIGTERM)
        log = finish(learner, 60)
        assert learner.returncode == 0, log[-3000:]
        for actor in (healthy, hung):
            actor_log = finish(actor, 60)
            assert "the learner says stop" in actor_log, actor_log[-3000:]
    finally:
        if puller is not None:
            puller.kill()
            puller.wait()
        stop(learner), stop(healthy), stop(hung)


def test_random_actor_kills_with_replacements(tiny_run, tmp_path):
    """kill -9 a random actor at a random step, 3 times with MAGNIFIED_SLOW, and start a replacement each time:
    training goes on until SIGTERM, which checkpoints its last step; every replacement's rollouts are trained on,
    and no policy version goes backwards."""
    root, init = tiny_run
    port = free_port()
    out = tmp_path / RUN
    rng = random.Random(9)
    learner = start_learner(root, init, out, port, 100_000, "--set", "rl.min_actors=2", "--set", "rl.ckpt_every=40")
    actors = [single_actor(root, port, 100), single_actor(root, port, 101)]
    killed, replacements = [], {}  # replacement actor pid -> the learner's policy version when it started
    try:
        wait_for(lambda: last_step(out) >= 5, 120, "5 learner steps")
        for k in range(3 if LONG else 1):
            at = last_step(out) + rng.randint(3, 12)
            wait_for(lambda: last_step(out) >= at, 60, f"learner step {at}")
            victim = actors.pop(rng.randrange(len(actors)))
            os.killpg(victim.pid, signal.SIGKILL)  # the actor, its launcher and its resource tracker
            killed.append(victim)
            started_at = read_progress(out)[-1]["policy_version"]
            actors.append(single_actor(root, port, 200 + k))
            pid = only_child(actors[-1])
            replacements[pid] = started_at
            wait_for(lambda: pid in archived_pids(out), 60, f"rollouts of replacement {k + 1} in the archive")
        learner.send_signal(signal.SIGTERM)
        log = finish(learner, 120)
        assert learner.returncode == 0, log[-3000:]
        for actor in actors:
            assert "the learner says stop" in finish(actor, 60)
    finally:
        for proc in (learner, *actors, *killed):
            stop(proc)
    progress = read_progress(out)
    assert progress[0]["step"] == 1
    assert_steps_and_versions_climb(progress)
    assert read_state(latest_checkpoint(out))["step"] == progress[-1]["step"], "SIGTERM checkpoints the last step"
    rollouts = list(iter_archive(out / "rollouts"))
    assert_actor_versions_climb(rollouts)
    for pid, started_at in replacements.items():
        first = min(r.policy_version for r in rollouts if actor_pid(r) == pid)
        assert first >= started_at, "a replacement starts from the learner's current weights, not version 0"


def test_learner_crash_resumes_optimizer_and_versions(tiny_run, tmp_path):
    """kill -9 the learner mid-run, restart it with --resume: the optimizer state goes on from the checkpoint
    (Adam's step count and second moments), versions go on from the checkpoint's and never go back, and the
    running actors rejoin without a restart."""
    root, init = tiny_run
    port = free_port()
    out = tmp_path / RUN
    every = 4
    learner = start_learner(root, init, out, port, 1000, "--set", f"rl.ckpt_every={every}")
    actors = start_actors(root, port, 2, "--set", "actor.connect_timeout_s=120")
    try:
        wait_for(lambda: last_step(out) >= 3 * every, 120, f"{3 * every} learner steps")
        learner.send_signal(signal.SIGKILL)
        learner.wait()
        resumed_from = latest_checkpoint(out)
        first = read_state(resumed_from)
        pids = {c.pid for c in actor_children(actors)}
        files_before = len(archive_files(out / "rollouts"))
        learner = start_learner(root, init, out, port, first["step"] + 2 * every, "--set", f"rl.ckpt_every={every}",
                                "--resume")
        log = finish(learner, 120)
        assert learner.returncode == 0, log[-3000:]
        assert f"resuming from {resumed_from}" in log
        assert "the learner says stop" in finish(actors, 60)
    finally:
        stop(learner), stop(actors)
    assert actors.returncode == 0, "the actors ran through the learner's crash"

    loaded = load_file(resumed_from / "optimizer.safetensors")
    after = checkpoint_dir(out, first["step"] + every) / "optimizer.safetensors"
    stepped = load_file(after)
    with safe_open(str(after), framework="pt") as f:
        beta2 = json.loads(f.metadata()[OPTIMIZER_META])["param_groups"][0]["betas"][1]
    assert loaded.keys() == stepped.keys() and any(k.endswith(".exp_avg_sq") for k in loaded)
    for key, old in loaded.items():
        new = stepped[key]
        if key.endswith(".step"):  # a fresh optimizer would count from 0
            assert float(new) == float(old) + every, key
        elif key.endswith(".exp_avg_sq"):  # v <- beta2 v + (1 - beta2) g^2 from the loaded v, never below
            assert torch.all(new >= old * beta2 ** every * (1 - 1e-5)), key

    progress = read_progress(out)
    crashed, resumed = progress[:-2 * every], progress[-2 * every:]  # the resumed run made 2 * every steps
    assert_steps_and_versions_climb(crashed), assert_steps_and_versions_climb(resumed)
    assert crashed[-1]["step"] >= first["step"] and resumed[0]["step"] == first["step"] + 1
    # The resumed run serves the checkpoint's weights as a version no weights of the crashed run had.
    served = first["policy_version"] if crashed[-1]["step"] == first["step"] else crashed[-1]["policy_version"] + 1
    assert f"policy version {served}" in log and resumed[0]["policy_version"] == served + 1
    versions = [p["policy_version"] for p in progress]
    assert versions == sorted(set(versions)), "policy versions never go backwards, across the restart too"
    saved = sorted((p for p in (out / "checkpoints").iterdir() if p.name.startswith("step_") and "." not in p.name))
    saved_versions = [read_state(p)["policy_version"] for p in saved]
    assert saved_versions == sorted(saved_versions), "checkpointed versions never go backwards"

    after_restart = [r for f in archive_files(out / "rollouts")[files_before:] for r in iter_archive(f)]
    assert {actor_pid(r) for r in after_restart} == pids, "both running actors rejoined"
    assert all(r.policy_version >= served - MAX_LAG for r in after_restart)
    assert_actor_versions_climb(after_restart)


# A peer that sends weight queries and then hangs (SIGSTOP) without reading the replies: the learner's
# replies to it back up in its transport.
STUCK_PULLER = r"""
import os, signal, sys, zenoh
from tests.bare_peer import open_bare_peer, wait_for_learner
port, run = sys.argv[1], sys.argv[2]
session = open_bare_peer(port)
wait_for_learner(session, run, timeout=30)
pending = [session.get(f"magnified/{run}/weights", timeout=60, congestion_control=zenoh.CongestionControl.BLOCK)
           for _ in range(40)]
os.kill(os.getpid(), signal.SIGSTOP)
"""
