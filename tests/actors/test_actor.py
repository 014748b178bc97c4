"""Actor helpers: scene shards, the command line, leaving after the learner's stop (the full loop runs in
tests/learner/test_rlft_processes.py)."""
import subprocess
import sys
from pathlib import Path

import numpy as np

from actors.actor import scene_shard

ROOT = Path(__file__).resolve().parents[2]


def test_shards_partition_the_scenes():
    shards = [scene_shard(10, i, 3) for i in range(3)]
    assert sorted(np.concatenate(shards).tolist()) == list(range(10))
    assert not set(shards[0]) & set(shards[1])
    # More actors than scenes: every actor still samples from all scenes.
    assert scene_shard(2, 5, 8).tolist() == [0, 1]


def test_cli_help_documents_every_flag():
    out = subprocess.run([sys.executable, "-m", "actors", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0
    for flag in ("--n", "--scenes", "--run", "--config", "--set"):
        assert flag in out.stdout


def test_actor_reward_overrides_are_refused_and_say_the_learner_wins():
    """An actor scores with the learner's reward config (it comes with the weights): its own --set reward.*
    would be ignored, so it is refused before any process starts."""
    out = subprocess.run([sys.executable, "-m", "actors", "--set", "reward.w_o=0.2"], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 2
    assert "reward.w_o=0.2" in out.stderr and "learner's reward config wins" in out.stderr
    assert "Traceback" not in out.stderr


def test_zero_actors_is_an_error():
    out = subprocess.run([sys.executable, "-m", "actors", "--n", "0"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 2 and out.stderr.startswith("error: --n 0")


class GoneLearner:
    """An actor endpoint whose learner said stop and then left."""

    actor_id = "actor0-test"

    def learner_alive(self) -> bool:
        return False

    def stop_requested(self) -> bool:
        return True


def test_an_actor_leaves_at_once_when_the_learner_said_stop_before_going(monkeypatch):
    """A busy actor can miss the learner's last seconds: the kept stop flag, not the liveliness, decides."""
    import actors.actor as actor_module
    from magnified.config import load_config

    def no_waiting(seconds):
        raise AssertionError(f"the actor waited {seconds} s for a learner that had finished")

    monkeypatch.setattr(actor_module.time, "sleep", no_waiting)
    actor = actor_module.Actor(GoneLearner(), [None] * 4, 0, 1, load_config(None, []), "r")
    actor.planner = object()  # weights already pulled
    actor.iteration = lambda: (_ for _ in ()).throw(AssertionError("sampled after the stop"))
    actor.run_loop(lambda: False)
