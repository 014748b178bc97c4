"""Distributed RLFT with real processes over loopback Zenoh: learner + 2 actors, faults, restarts, junk."""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys

import numpy as np

from magnified.config import load_config
from magnified.inputs.codec import upsample
from magnified.io.archive import iter_archive
from magnified.io.checkpoint import latest_checkpoint, read_state
from tests.processes import (ROOT, TINY, actor_children, env, finish, free_port, start_actors,
                             start_learner, stop, wait_for)


def test_learner_and_two_actors_train_and_archive(tiny_run, tmp_path):
    root, init = tiny_run
    port = free_port()
    out = tmp_path / "rlft"
    learner = start_learner(root, init, out, port, 10, "--set", "rl.min_actors=2")
    actors = start_actors(root, port)
    try:
        log = finish(learner, 240)
        assert learner.returncode == 0, log[-3000:]
        actors_log = finish(actors, 60)
    finally:
        stop(learner), stop(actors)
    assert actors.returncode == 0, actors_log[-3000:]
    assert "the learner says stop" in actors_log
    rollouts = list(iter_archive(out / "rollouts"))
    assert len(rollouts) >= 10 * 4  # 10 steps of batch 4 (tiny config)
    assert len({r.actor_id for r in rollouts}) == 2, "trained on rollouts from both actors"
    versions = [r.policy_version for r in rollouts]
    assert max(versions) > min(versions) == 0, "the versions stamped in rollouts increase"
    per_actor = {}
    for r in rollouts:
        assert r.policy_version >= per_actor.get(r.actor_id, 0), "one actor's versions never go backwards"
        per_actor[r.actor_id] = r.policy_version
    state = read_state(latest_checkpoint(out))
    assert state["step"] == 10 and state["policy_version"] == 10
    assert list((out / "tb").glob("events.out.tfevents.*")), "TensorBoard events written"


def test_median_plans_cross_the_wire_from_both_actors(tiny_run, tmp_path):
    root, init = tiny_run
    port, out = free_port(), tmp_path / "median"
    both = ("--set", "rl.counterfactual=3", "--set", "actor.median_plans=true")
    # 10 steps, as above: the first actor's rollouts queue up while the learner waits for the second, and on a
    # fast machine they alone filled 3 steps
    learner = start_learner(root, init, out, port, 10, "--set", "rl.min_actors=2", *both)
    actors = start_actors(root, port, 2, *both)
    try:
        log = finish(learner, 240)
        assert learner.returncode == 0, log[-3000:]
        finish(actors, 60)
    finally:
        stop(learner), stop(actors)
    median = [r for r in iter_archive(out / "rollouts") if r.decoding == "median"]
    assert len({r.actor_id for r in median}) == 2 and all(len(r.alt_positions) for r in median)


def test_closed_loop_learner_and_two_actors(tiny_run, tmp_path):
    """actor.mode = closed_loop over Zenoh: every archived rollout is one re-plan of a simulated drive, and
    its executed segment is what the simulator drove (waypoint dynamics follow the plan exactly)."""
    root, init = tiny_run
    port = free_port()
    out = tmp_path / "rlft"
    closed = ["--set", "actor.mode=closed_loop", "--set", "actor.scenes_per_batch=1"]
    learner = start_learner(root, init, out, port, 4, "--set", "rl.min_actors=2")
    actors = start_actors(root, port, 2, *closed)
    try:
        log = finish(learner, 240)
        assert learner.returncode == 0, log[-3000:]
        actors_log = finish(actors, 60)
    finally:
        stop(learner), stop(actors)
    assert actors.returncode == 0, actors_log[-3000:]
    rollouts = list(iter_archive(out / "rollouts"))
    # One actor's drives (8 rollouts each) may fill all 4 batches when the other starts late on a loaded
    # machine; that both actors' rollouts are trained on is the open-loop test's claim.
    assert rollouts and all(r.mode == "closed_loop" for r in rollouts)
    drives: dict[str, list] = {}
    for r in rollouts:
        drives.setdefault(r.episode_id, []).append(r)
    whole = [d for d in drives.values() if len(d) == 8]
    assert whole, "at least one whole drive (80 steps, a re-plan every 10) was trained on"
    for drive in whole:
        assert sorted(r.replan_index for r in drive) == list(range(8))
        assert sorted(r.time_index - drive[0].time_index + 10 * drive[0].replan_index for r in drive) == \
            [10 * i for i in range(8)]
    traj = load_config(TINY).trajectory
    for r in rollouts:
        assert r.executed_xy.shape == (10, 2)
        if r.parse_ok:
            np.testing.assert_allclose(r.executed_xy, upsample(r.waypoints, traj.output_hz, traj.sim_hz)[:10], atol=1e-3)


def test_actor_kill_restart_learner_and_junk_messages(tiny_run, tmp_path):
    """kill -9 one actor: training continues; kill -9 the learner, restart with --resume: the running
    actors rejoin without a restart; junk on the rollouts topic is rejected and counted."""
    root, init = tiny_run
    port = free_port()
    out = tmp_path / "rlft"
    learner = start_learner(root, init, out, port, 1000, "--set", "rl.ckpt_every=2")
    actors = start_actors(root, port, 2, "--set", "actor.connect_timeout_s=120")
    try:
        wait_for(lambda: latest_checkpoint(out) is not None, 180, "the first learner checkpoint")
        children = actor_children(actors)
        assert len(children) == 2
        children[0].kill()  # kill -9 one actor
        learner.send_signal(signal.SIGKILL)  # and the learner, mid-run
        learner.wait()
        first = read_state(latest_checkpoint(out))
        survivor = children[1]
        assert survivor.is_running()

        learner = start_learner(root, init, out, port, first["step"] + 12, "--set", "rl.ckpt_every=2", "--resume")
        junk = subprocess.run([sys.executable, "-c", JUNK, str(port), "rlft"], env=env(), cwd=ROOT,
                              capture_output=True, text=True, timeout=60)
        assert junk.returncode == 0, junk.stderr
        try:
            log = finish(learner, 240)
        except BaseException:
            print("actors output:\n", stop(actors)[-4000:])
            raise
        assert learner.returncode == 0, log[-3000:]
        assert "resuming from" in log and f"step {first['step']}" in log
        rejected = json.loads(re.search(r"rejected messages: (\{.*\})", log).group(1).replace("'", '"'))
        assert sum(rejected.values()) >= 10, rejected
        finish(actors, 60)
    finally:
        stop(learner), stop(actors)
    final = read_state(latest_checkpoint(out))
    assert final["step"] == first["step"] + 12
    assert final["policy_version"] >= first["policy_version"] + 8, "versions never go backwards"
    after = [r for r in iter_archive(out / "rollouts") if r.policy_version > first["policy_version"]]
    assert any(r.actor_id.endswith(f"-{survivor.pid}") for r in after), "the running actor rejoined"


JUNK = r"""
import os, sys, time, zenoh
from tests.bare_peer import open_bare_peer, wait_for_learner
port, run = sys.argv[1], sys.argv[2]
with open_bare_peer(port) as s:
    wait_for_learner(s, run, timeout=50)
    pub = s.declare_publisher(f"magnified/{run}/rollouts/junk", congestion_control=zenoh.CongestionControl.BLOCK,
                              reliability=zenoh.Reliability.RELIABLE)
    deadline = time.monotonic() + 50
    while not pub.matching_status.matching:  # the token can come before the learner's rollout subscriber reaches us
        assert time.monotonic() < deadline, "no rollout subscriber"
        time.sleep(0.05)
    for i in range(30):
        pub.put(os.urandom(16 + i * 7) if i % 2 else b"\x08\x63" + os.urandom(40))
        time.sleep(0.005)
    time.sleep(1.0)
"""
