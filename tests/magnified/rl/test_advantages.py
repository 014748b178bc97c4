"""Advantage estimators: the group leave-one-out baseline per waypoint, by hand and its invariants, and group_value."""
import pytest
import torch

from magnified.rl.advantages import group_advantages, group_normalise, informative_fraction, waypoint_of_token
from magnified.rl.loss import advantages, rewards_to_go, rl_loss


def _batch(rewards, ends, group):
    """Right-padded (B, L) rewards with masks from per-row lists, ends (B, K) with validity."""
    b, l, k = len(rewards), max(map(len, rewards)), max(map(len, ends))
    r, m = torch.zeros(b, l), torch.zeros(b, l, dtype=torch.bool)
    e, ok = torch.zeros(b, k, dtype=torch.long), torch.zeros(b, k, dtype=torch.bool)
    for i, (row, end) in enumerate(zip(rewards, ends)):
        r[i, :len(row)], m[i, :len(row)] = torch.tensor(row), True
        e[i, :len(end)], ok[i, :len(end)] = torch.tensor(end), True
    return r, m, torch.tensor(group), e, ok


def test_leave_one_out_per_waypoint_by_hand():
    # Three plans of one scene, two waypoints each: waypoint 0 on tokens 0-1 (reward on 1), waypoint 1 on 2-3.
    rewards = [[0, -1, 0, 0, 0], [0, 0, 0, -2, 0], [0, 0, 0, 0, 0]]
    r, m, g, e, ok = _batch(rewards, [[1, 3], [1, 3], [1, 3]], [0, 0, 0])
    q = rewards_to_go(r, m, 1.0)  # plan 0: -1 -1 0 0 0; plan 1: -2 -2 -2 -2 0; plan 2: 0
    adv = group_advantages(q, m, g, e, ok)
    # plan 0, waypoint 0 (tokens 0-1): -1 - mean(-2, 0) = 0; waypoint 1 (tokens 2-3): 0 - mean(-2, 0) = 1;
    # token 4 (after the last waypoint): 0 - 0 = 0
    torch.testing.assert_close(adv[0], torch.tensor([0.0, 0.0, 1.0, 1.0, 0.0]))
    # plan 1: waypoint 0: -2 - mean(-1, 0) = -1.5; waypoint 1: -2 - mean(0, 0) = -2
    torch.testing.assert_close(adv[1], torch.tensor([-1.5, -1.5, -2.0, -2.0, 0.0]))
    torch.testing.assert_close(adv[2], torch.tensor([1.5, 1.5, 1.0, 1.0, 0.0]))
    assert waypoint_of_token(e, ok, 5)[0].tolist() == [0, 0, 1, 1, 2]


def test_equal_returns_and_lonely_plans_get_zero():
    rewards = [[0, -1, 0, -1], [0, -1, 0, -1], [0, 0, -3, 0]]
    r, m, g, e, ok = _batch(rewards, [[1, 3], [1, 3], [2]], [0, 0, 1])  # group 0 equal; group 1 alone
    adv = group_advantages(rewards_to_go(r, m, 1.0), m, g, e, ok)
    assert torch.count_nonzero(adv) == 0
    assert informative_fraction(rewards_to_go(r, m, 1.0)[:, 0], g) == 0.0


def test_a_shorter_plan_is_compared_by_what_it_has_left():
    # plan 1 wrote one waypoint and failed (penalty -5 on token 2); plan 0 wrote two clean waypoints
    r, m, g, e, ok = _batch([[0, 0, 0, 0], [0, 0, -5]], [[1, 3], [1]], [7, 7])
    q = rewards_to_go(r, m, 1.0)
    adv = group_advantages(q, m, g, e, ok)
    torch.testing.assert_close(adv[0], torch.tensor([5.0, 5.0, 5.0, 5.0]))  # others' return from w: -5 (remainder)
    torch.testing.assert_close(adv[1, :3], torch.tensor([-5.0, -5.0, -5.0]))
    assert informative_fraction(q[:, 0], g) == 1.0


def test_group_normalise_keeps_zero_and_scales_each_group():
    adv = torch.tensor([[2.0, 2.0], [-2.0, -2.0], [0.0, 0.0], [0.0, 0.0]])
    m = torch.ones(4, 2, dtype=torch.bool)
    out = group_normalise(adv, m, torch.tensor([0, 0, 1, 1]))
    torch.testing.assert_close(out[:2].abs(), torch.ones(2, 2), atol=1e-4, rtol=0)
    assert torch.count_nonzero(out[2:]) == 0


def test_the_loss_gives_a_group_of_equal_plans_no_policy_gradient():
    torch.manual_seed(0)
    b, l, v = 4, 5, 7
    logits = torch.randn(b, l, v, requires_grad=True)
    actions = torch.randint(0, v, (b, l))
    m = torch.ones(b, l, dtype=torch.bool)
    rewards = torch.zeros(b, l)
    rewards[:, 2] = -1.0  # every plan of the scene pays the same
    ends, ok = torch.tensor([[2, 4]] * b), torch.ones(b, 2, dtype=torch.bool)
    kw = dict(alpha=0.0, value_coef=0.0, group=torch.zeros(b, dtype=torch.long), waypoint_ends=ends,
              waypoint_ends_valid=ok, advantage_norm="none")
    loss = rl_loss(logits, logits.detach(), torch.zeros(b, l), actions, rewards, m, baseline="group", **kw)
    loss.total.backward()
    assert float(loss.pg) == 0.0 and torch.count_nonzero(logits.grad) == 0
    # the paper's estimator with the same rewards does move the policy (its fresh value baseline is 0)
    value = rl_loss(logits, logits.detach(), torch.zeros(b, l), actions, rewards, m, baseline="value", **kw)
    assert float(value.pg) != 0.0
    with pytest.raises(ValueError):
        rl_loss(logits, logits.detach(), torch.zeros(b, l), actions, rewards, m, baseline="critic", **kw)


def test_group_value_takes_the_value_baseline_only_for_a_plan_alone_in_its_group():
    rewards = [[0, -1, 0, 0], [0, 0, 0, 0], [0, 0, -3, 0]]
    r, m, g, e, ok = _batch(rewards, [[1, 3], [1, 3], [2]], [0, 0, 1])  # group 1: one plan (a closed-loop re-plan)
    q = rewards_to_go(r, m, 1.0)
    values = torch.tensor([[9.0, 9.0, 9.0, 9.0], [9.0, 9.0, 9.0, 9.0], [-1.0, -1.0, -1.0, 0.0]])
    raw, _ = advantages(q, values, m, g, e, ok, baseline="group_value", advantage_norm="none")
    group, _ = advantages(q, values, m, g, e, ok, baseline="group", advantage_norm="none")
    torch.testing.assert_close(raw[:2], group[:2])  # the pair keeps the leave-one-out baseline, values unused
    torch.testing.assert_close(raw[2], torch.tensor([-2.0, -2.0, -2.0, 0.0]))  # Q - V: -3 - (-1), then 0 - 0
    assert torch.count_nonzero(group[2]) == 0  # which the group baseline leaves at zero
