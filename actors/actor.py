"""One actor process: pull weights, sample scenes, plan, score per token, publish rollouts."""
from __future__ import annotations

import logging
import os
import signal
import sys
import time

import numpy as np
import torch

from magnified.io.checkpoint import CheckpointError, load_state_tensors
from magnified.config import Config
from magnified.errors import USER_ERRORS, error_line
from magnified.policy.planner import ModelPlanner
from magnified.rl.rewards import Reward
from magnified.rl.selection import SceneSelector
from magnified.transport.endpoints import ActorEndpoint
from magnified.io.weights_integrity import WeightsRefused
from magnified.transport.session import LearnerNotFound, open_session, resolve_run
from magnified.io.weights import unpack_weights
from magnified.policy.loading import policy_from_weights
from sim.rollouts import collect
from sim.scenes.womd import SceneDataset

log = logging.getLogger("actors")


def scene_shard(num_scenes: int, index: int, count: int) -> np.ndarray:
    """Actor `index` of `count` samples from every count-th scene (all scenes when there are fewer)."""
    shard = np.arange(index, num_scenes, count)
    return shard if len(shard) else np.arange(num_scenes)


class Actor:
    """Plans on sampled scenes with the latest weights it pulled and publishes scored rollouts."""

    def __init__(self, endpoint: ActorEndpoint, dataset, index: int, count: int, cfg: Config, run: str):
        self.endpoint, self.dataset, self.cfg, self.run = endpoint, dataset, cfg, run
        self.actor_id = endpoint.actor_id
        self.seed = cfg.actor.seed + index
        self.rng = np.random.default_rng(self.seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.shard = scene_shard(len(dataset), index, count)
        self.version, self.planner, self.reward, self.selector = -1, None, None, None
        self.batches = 0  # batches sampled: with the actor id, what makes each scene's group id unique
        self.sent, self.started = 0, time.monotonic()

    def pull(self) -> None:
        """Fetch, verify and load the learner's latest weights."""
        version, blob = self.endpoint.pull_weights()
        if self.planner is None:
            loaded = policy_from_weights(blob, device="cpu")
            policy, tokenizer, wcfg = loaded.policy, loaded.tokenizer, loaded.cfg
            # Model inputs, sampling temperature and the reward follow the learner's config.
            self.planner = ModelPlanner(policy, tokenizer, wcfg)
            self.reward = Reward(wcfg.reward)
            self.selector = SceneSelector(self.shard, wcfg.rl, self.rng)  # the learner's rl.scene_selection
        else:
            state = unpack_weights(blob).state
            load_state_tensors(self.planner.policy, state)
        self.version = version

    def iteration(self) -> int:
        """Sample a batch of scenes, plan, score, publish; returns rollouts sent."""
        picks = self.selector.draw(self.cfg.actor.scenes_per_batch, self.version)
        rollouts = collect(self.planner, self.reward, [self.dataset[int(i)] for i in picks], self.cfg, run=self.run,
                           actor_id=self.actor_id, policy_version=self.version, seed=self.seed,
                           generator=self.generator, batch_index=self.batches)
        self.selector.observe(picks, rollouts, self.version)
        self.batches += 1
        self.endpoint.send_rollouts(rollouts)
        self.sent += len(rollouts)
        return len(rollouts)

    def ensure_learner(self, should_stop) -> bool:
        """While the learner is away (crashed, restarting), wait for it instead of sampling into the void;
        False if it stays away past actor.connect_timeout_s or a stop is requested."""
        if self.endpoint.learner_alive():
            return True
        log.info("%s: the learner is gone; waiting up to %.0f s for it to come back", self.actor_id,
                 self.cfg.actor.connect_timeout_s)
        deadline = time.monotonic() + self.cfg.actor.connect_timeout_s
        while not should_stop() and time.monotonic() < deadline:
            if self.endpoint.learner_alive():
                log.info("%s: the learner is back", self.actor_id)
                return True
            time.sleep(0.5)
        return False

    def try_pull(self) -> bool:
        """Pull new weights; a refused or missing reply is logged and retried later, never fatal."""
        try:
            self.pull()
            return True
        except (WeightsRefused, CheckpointError, TimeoutError) as e:  # CheckpointError: a blob of another shape
            log.warning("%s: weights pull failed (%s); keeping version %d and retrying", self.actor_id, e,
                        self.version)
            time.sleep(1.0)
            return False

    def learner_is_backed_up(self) -> bool:
        """Whether the learner's queue already holds a full batch beyond the one it is gathering: then
        sampling more only makes stale rollouts (the learner would drop them, or train off-policy)."""
        status = self.endpoint.learner_status() or {}
        batch = (self.planner.cfg if self.planner is not None else self.cfg).rl.batch_size  # the learner's
        return int(status.get("queue_depth", 0)) >= 2 * batch

    def run_loop(self, should_stop) -> None:
        while self.planner is None:
            if should_stop() or not self.ensure_learner(should_stop):
                return
            self.try_pull()
        last_print = 0.0
        while not should_stop():
            # The stop flag first: a learner that said stop and left (while this actor was busy sampling) is done,
            # not crashed, and is not waited for.
            if self.endpoint.stop_requested():
                log.info("%s: the learner says stop", self.actor_id)
                break
            if not self.ensure_learner(should_stop):
                log.info("%s: no learner came back; stopping", self.actor_id)
                break
            announced = self.endpoint.latest_announced_version()
            # != rather than >: a learner restarted from an older checkpoint serves a lower version.
            if announced is not None and announced != self.version and not self.try_pull():
                continue
            if self.learner_is_backed_up():
                time.sleep(0.05)  # backpressure: rollouts made now would only age in the learner's queue
                continue
            self.iteration()
            now = time.monotonic()
            if now - last_print > 5.0:
                rate = self.sent / max(now - self.started, 1e-9)
                lag = (announced - self.version) if announced is not None else 0
                log.info("%s: %d rollouts (%.1f/s), policy version %d, lag %d; %s", self.actor_id, self.sent, rate,
                         self.version, lag, self.selector.summary())
                last_print = now


def actor_main(index: int, count: int, cfg: Config, scenes, run: str, report=None) -> None:
    """Entry point of actor process `index` of `count` (run under multiprocessing spawn). An error of the
    project's own or of the OS goes to the parent as one line through `report` (a Connection; the parent
    prints it once) and the process exits with 2; without `report` it is raised."""
    try:
        _actor(index, count, cfg, scenes, run)
    except USER_ERRORS as e:
        if report is None:
            raise
        line = error_line(e)
        if isinstance(e, LearnerNotFound):
            line += f" (connecting to {', '.join(cfg.transport.connect)})"
        report.send_bytes(line.encode("utf-8"))
        sys.exit(2)


def _actor(index: int, count: int, cfg: Config, scenes, run: str) -> None:

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", datefmt="%H:%M:%S")
    torch.set_num_threads(1)
    stopping = {"flag": False}

    def _stop(signum, frame):
        stopping["flag"] = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    dataset = SceneDataset(scenes)
    with open_session(cfg.transport, "actor") as session:
        run = resolve_run(session, run, cfg.actor.connect_timeout_s)
        actor_id = f"actor{index}-{os.getpid()}"
        with ActorEndpoint(session, run, actor_id) as endpoint:
            endpoint.wait_for_learner(cfg.actor.connect_timeout_s)
            log.info("%s joined run %r with %d scenes", actor_id, run, len(dataset))
            Actor(endpoint, dataset, index, count, cfg, run).run_loop(lambda: stopping["flag"])
    log.info("actor %d stopped", index)
