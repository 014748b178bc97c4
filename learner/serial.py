"""Serial RLFT: the actor runs inside the learner process (`python -m learner --serial`).

The learner's endpoint interface (publish_weights, take, live_actors, ...) served in-process: `take`
samples fresh rollouts with the learner's current weights through the same `sim.rollouts.collect` path as
the actor processes, so every batch is on-policy (lag 0) and no network is involved. This is for a
single machine, debugging, and the experiment grid of `python -m experiments.reproduce`; the distributed
path (learner + `python -m actors`) trains the same loss on the same rollouts.
"""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import torch

from magnified.policy.planner import ModelPlanner
from magnified.rl.rewards import Reward
from magnified.rl.selection import SceneSelector
from magnified.io.rollout import RolloutData
from sim.rollouts import collect, rollouts_per_scene
from magnified.transport.endpoints import IntakeStats

ACTOR_ID = "serial"


class SerialEndpoint:
    """Rollouts made on demand by the learner's own policy; the sampling stream depends only on
    (actor.seed, learner step), so a resumed run samples what the uninterrupted one would have."""

    def __init__(self, worker, dataset) -> None:
        self.worker, self.dataset = worker, dataset
        self.cfg = worker.cfg
        self.planner = ModelPlanner(worker.sampling_policy, worker.tokenizer, worker.cfg)
        self.reward = Reward(worker.cfg.reward)
        self.selector = SceneSelector(np.arange(len(dataset)), worker.cfg.rl, np.random.default_rng(worker.cfg.actor.seed))
        self.version = -1
        self.made = 0

    def publish_weights(self, blob: bytes, version: int) -> None:
        """The weights are the learner's own tensors: only the version moves."""
        self.version = version

    def take(self, n: int, timeout_s: float = 1.0) -> list[RolloutData]:
        """n fresh rollouts: ceil(n / rollouts per scene) scenes (actor.samples_per_scene plans each, times the
        re-plans of a drive in closed loop)."""
        per_scene = rollouts_per_scene(self.cfg)
        step = self.worker.step
        seed = self.cfg.actor.seed
        rng = np.random.default_rng([seed, step])
        picks = self.selector.draw(math.ceil(n / per_scene), self.version, rng)
        generator = torch.Generator(device=self.planner.policy.device).manual_seed(int(rng.integers(2 ** 62)))
        policy = self.planner.policy
        was_training = policy.training
        policy.eval()
        try:
            rollouts = collect(self.planner, self.reward, [self.dataset[int(i)] for i in picks], self.cfg,
                               run=self.worker.run, actor_id=ACTOR_ID, policy_version=self.version, seed=seed,
                               generator=generator, batch_index=self.made)
        finally:
            policy.train(was_training)
        self.selector.observe(picks, rollouts, self.version)
        self.made += len(rollouts)
        return rollouts[:n]

    def live_actors(self) -> list[str]:
        return [ACTOR_ID]

    def queue_depth(self) -> int:
        return 0

    def rejected(self) -> Counter[str]:
        return Counter()

    def stats(self):
        """The intake counters of the network endpoint: everything made here is accepted."""

        return IntakeStats(messages=0, bytes=0, accepted=self.made, rejected={}, dropped_full=0, queue_depth=0,
                           per_actor={ACTOR_ID: self.made})

    def publish_status(self, status: dict) -> None:
        """Nobody listens in serial mode."""

    def __enter__(self) -> "SerialEndpoint":
        return self

    def __exit__(self, *exc) -> None:
        return None
