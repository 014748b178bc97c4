"""Learner diagnostics: the policy gradient's agreement between two halves of a batch, and sampled cost by version."""
from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

from magnified.io.rollout import RolloutData


def halves(group: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Row indices (a, b) of two halves of a batch that keep each group whole (alternate groups in order of
    first appearance), so each half's gradient is an independent estimate; a single group splits by rows."""
    order = torch.unique_consecutive(group).tolist()  # group ids in order of appearance, runs merged
    distinct = list(dict.fromkeys(order))
    rows = torch.arange(len(group), device=group.device)
    if len(distinct) < 2:
        mid = len(group) // 2
        return rows[:mid], rows[mid:]
    in_a = torch.zeros_like(group, dtype=torch.bool)
    for g in distinct[::2]:
        in_a |= group == g
    return rows[in_a], rows[~in_a]


def grad_cosine(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    """Cosine between two gradients given as matching lists of tensors; 0 when either is zero."""
    dot = sum(float((x.double() * y.double()).sum()) for x, y in zip(a, b))
    na = sum(float((x.double() ** 2).sum()) for x in a) ** 0.5
    nb = sum(float((y.double() ** 2).sum()) for y in b) ** 0.5
    return dot / (na * nb) if na > 0 and nb > 0 else 0.0


class VersionCosts:
    """Sampled cost by policy version: the overlap and off-road rates and the mean return of every rollout a
    version produced. A version is closed (and reported once) when no later rollout of it can be trained:
    once the learner is more than `max_lag` versions past it, or at the end (`close_all`)."""

    def __init__(self, max_lag: int) -> None:
        self.max_lag = max_lag
        self.sums: dict[int, np.ndarray] = defaultdict(lambda: np.zeros(4))  # n, overlap, offroad, return

    def add(self, rollouts: list[RolloutData], version: int) -> list[tuple[int, dict[str, float]]]:
        """Count a batch's rollouts; returns the versions closed by the learner reaching `version`."""
        for r in rollouts:
            self.sums[r.policy_version] += (1.0, float((r.overlap_counts > 0).any()), float(r.offroad.any()),
                                            float(r.token_rewards.sum()))
        return self._close([v for v in self.sums if v < version - self.max_lag])

    def close_all(self) -> list[tuple[int, dict[str, float]]]:
        return self._close(list(self.sums))

    def _close(self, versions: list[int]) -> list[tuple[int, dict[str, float]]]:
        out = []
        for v in sorted(versions):
            n, overlap, offroad, ret = self.sums.pop(v)
            out.append((v, {"rollouts": n, "overlap_rate": overlap / n, "offroad_rate": offroad / n,
                            "return": ret / n}))
        return out
