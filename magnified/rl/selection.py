"""Which scenes an actor samples: uniformly, or mostly the informative ones (rl.scene_selection).

A scene is informative for the current policy when the plans sampled for it differ in cost: only then does a
group baseline see a contrast between its plans (a group whose returns are all equal carries no gradient). With
few plans a scene many groups are all clean; at 4 plans a scene about 55-61 % of uniform groups already
differed (docs/notebook.md, where this selection is measured against uniform).

Screening is done by sampling itself: every group an actor samples is scored anyway, and that score tells
whether its scene is informative for the policy that sampled it. The first batches are uniform (the screening
pass, and they train too); afterwards a batch draws `1 - rl.uniform_fraction` of its scenes from the
informative pool and the rest uniformly, so new scenes keep being screened. A pool scene drawn again is
screened again by the current policy, and leaves the pool once its plans all cost the same; one not drawn
for `rl.rescreen_every` policy versions is dropped until a uniform draw finds it again.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

COST_EPS = 1e-6  # returns closer than this count as equal


def plan_returns(rollouts: Sequence, num_scenes: int) -> list[list[float]]:
    """Each scene position's whole-plan returns (the sum of a plan's token rewards), read from the group id
    "<actor>:<batch>:<position>" of the rollouts `collect` made for one batch. In closed loop only a drive's
    first plan carries a group id, and its return holds the rest of the drive as its return to go."""
    out: list[list[float]] = [[] for _ in range(num_scenes)]
    for r in rollouts:
        if not r.group_id or r.replan_index != 0:
            continue
        pos = int(r.group_id.rsplit(":", 1)[1])
        if 0 <= pos < num_scenes:
            out[pos].append(float(np.sum(r.token_rewards)))
    return out


def is_informative(returns: Sequence[float]) -> bool:
    """Some of the scene's plans cost more than others (at least two plans)."""
    return len(returns) > 1 and max(returns) - min(returns) > COST_EPS


class SceneSelector:
    """Draws scene indices from `candidates` (an actor's shard) by rl.scene_selection."""

    def __init__(self, candidates: np.ndarray, rl, rng: np.random.Generator):
        if not len(candidates):
            raise ValueError("no scenes to select from")
        self.candidates, self.rng = np.asarray(candidates, dtype=np.int64), rng
        self.mode, self.uniform_fraction, self.rescreen_every = rl.scene_selection, rl.uniform_fraction, rl.rescreen_every
        self.pool: dict[int, int] = {}  # informative scene -> the policy version that screened it
        self.screened = self.found = 0  # groups screened and found informative, over the actor's life

    def draw(self, n: int, version: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """n scene indices for a batch sampled by policy `version` (from `rng`, else the selector's own)."""
        rng = self.rng if rng is None else rng
        uniform = rng.choice(self.candidates, size=n)
        if self.mode == "uniform":
            return uniform
        self.pool = {i: v for i, v in self.pool.items() if version - v <= self.rescreen_every}
        if not self.pool:
            return uniform
        pooled = rng.choice(np.fromiter(self.pool, dtype=np.int64, count=len(self.pool)), size=n)
        return np.where(rng.random(n) < self.uniform_fraction, uniform, pooled)

    def observe(self, picks: np.ndarray, rollouts: Sequence, version: int) -> None:
        """Screen the batch's scenes with the returns of their plans (`picks` in the order collect got them)."""
        if self.mode == "uniform":
            return
        for index, returns in zip(picks, plan_returns(rollouts, len(picks))):
            if len(returns) < 2:
                continue
            self.screened += 1
            if is_informative(returns):
                self.found += 1
                self.pool[int(index)] = version
            else:
                self.pool.pop(int(index), None)

    def summary(self) -> str:
        """One line for the actor's status log."""
        if self.mode == "uniform":
            return "uniform scenes"
        share = self.found / self.screened if self.screened else 0.0
        return f"informative pool {len(self.pool)} scenes ({share:.0%} of {self.screened} groups informative)"
