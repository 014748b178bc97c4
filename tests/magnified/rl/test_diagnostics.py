"""Learner diagnostics: halves that keep groups whole, the gradient cosine, sampled cost by policy version."""
import numpy as np
import pytest
import torch

from magnified.io.rollout import RolloutData
from magnified.rl.diagnostics import VersionCosts, grad_cosine, halves


def test_halves_keep_groups_whole():
    group = torch.tensor([3, 3, 7, 7, 1, 1, 7, 9])
    a, b = halves(group)
    assert sorted(a.tolist() + b.tolist()) == list(range(8))
    assert set(group[a].tolist()) == {3, 1} and set(group[b].tolist()) == {7, 9}
    a, b = halves(torch.zeros(5, dtype=torch.int64))  # one group: split by rows
    assert a.tolist() == [0, 1] and b.tolist() == [2, 3, 4]


def test_grad_cosine():
    x = [torch.tensor([1.0, 0.0]), torch.tensor([[2.0]])]
    assert grad_cosine(x, x) == pytest.approx(1.0)
    assert grad_cosine(x, [-t for t in x]) == pytest.approx(-1.0)
    assert grad_cosine(x, [torch.tensor([0.0, 1.0]), torch.tensor([[0.0]])]) == pytest.approx(0.0)
    assert grad_cosine(x, [torch.zeros(2), torch.zeros(1, 1)]) == 0.0


def rollout(version, overlap, offroad=False):
    n = 3
    rewards = np.zeros(n, np.float32)
    rewards[-1] = -float(overlap)
    return RolloutData(run="r", actor_id="a", policy_version=version, scene_id="s", time_index=10, seed=0,
                       raster=np.zeros((8, 8, 3), np.uint8), prompt_ids=np.ones(2, np.int64),
                       output_ids=np.ones(n, np.int64), sample_logprobs=np.zeros(n), token_rewards=rewards,
                       waypoints=np.zeros((1, 2)), overlap_counts=np.array([overlap]), offroad=np.array([offroad]),
                       parse_ok=True)


def test_version_costs_close_each_version_once():
    costs = VersionCosts(max_lag=1)
    assert costs.add([rollout(0, 1), rollout(0, 0)], version=1) == []  # version 0 may still arrive
    closed = costs.add([rollout(0, 1), rollout(1, 0, offroad=True)], version=2)
    assert [v for v, _ in closed] == [0]
    assert closed[0][1] == {"rollouts": 3.0, "overlap_rate": pytest.approx(2 / 3), "offroad_rate": 0.0,
                            "return": pytest.approx(-2 / 3)}
    rest = costs.close_all()
    assert [v for v, _ in rest] == [1] and rest[0][1]["offroad_rate"] == 1.0
    assert costs.close_all() == []
