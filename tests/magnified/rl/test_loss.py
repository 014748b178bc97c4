"""The RLFT loss against hand-computed values."""
import math

import pytest
import torch

from magnified.rl.loss import (counterfactual_rows, kl_to_reference, normalise, rewards_to_go, rl_loss,
                               sequence_level)


def test_rewards_to_go_by_hand():
    r = torch.tensor([[1.0, 0.0, -2.0, 5.0]])
    m = torch.tensor([[True, True, True, False]])
    q = rewards_to_go(r, m, gamma=0.5)
    # t=2: -2; t=1: 0 + 0.5*-2 = -1; t=0: 1 + 0.5*-1 = 0.5; masked token (after EOS) ignored
    assert torch.allclose(q, torch.tensor([[0.5, -1.0, -2.0, 0.0]]))
    assert torch.allclose(rewards_to_go(r, m, 1.0), torch.tensor([[-1.0, -2.0, -2.0, 0.0]]))


def test_normalise_uses_only_valid_tokens():
    x = torch.tensor([[1.0, 3.0, 100.0]])
    m = torch.tensor([[True, True, False]])
    out = normalise(x, m)
    assert torch.allclose(out, torch.tensor([[-1.0, 1.0, 0.0]]), atol=1e-4)


def test_exact_kl_by_hand_and_estimators():
    p = torch.tensor([0.5, 0.25, 0.25])
    q = torch.tensor([0.25, 0.5, 0.25])
    logits = p.log().view(1, 1, 3)
    ref = q.log().view(1, 1, 3)
    exact = 0.5 * math.log(2) + 0.25 * math.log(0.5)
    a = torch.tensor([[0]])
    assert kl_to_reference(logits, ref, a, "exact").item() == pytest.approx(exact, abs=1e-6)
    assert kl_to_reference(logits, ref, a, "k1").item() == pytest.approx(math.log(2), abs=1e-6)
    r = 0.5  # q(a) / p(a)
    assert kl_to_reference(logits, ref, a, "k3").item() == pytest.approx(r - 1 - math.log(r), abs=1e-6)
    with pytest.raises(ValueError):
        kl_to_reference(logits, ref, a, "k9")


def test_sequence_level_moves_sum_to_last_valid_token():
    r = torch.tensor([[1.0, -2.0, 0.5, 9.0], [3.0, 0.0, 0.0, 0.0]])
    m = torch.tensor([[True, True, True, False], [True, False, False, False]])
    out = sequence_level(r, m)
    assert torch.allclose(out, torch.tensor([[0.0, 0.0, -0.5, 0.0], [3.0, 0.0, 0.0, 0.0]]))


def test_loss_terms_by_hand():
    # Two sequences of two tokens over a 2-token vocabulary; the second row's last token is padding.
    logits = torch.zeros(2, 2, 2, requires_grad=True)  # uniform policy: log p = log 0.5
    ref = torch.zeros(2, 2, 2)  # identical reference: KL = 0
    values = torch.tensor([[0.0, 0.0], [1.0, 0.0]], requires_grad=True)
    actions = torch.tensor([[0, 1], [1, 0]])
    rewards = torch.tensor([[0.0, -1.0], [0.0, 7.0]])
    mask = torch.tensor([[True, True], [True, False]])
    out = rl_loss(logits, ref, values, actions, rewards, mask, alpha=0.25, gamma=1.0, value_coef=0.5)
    # returns: row0 [-1, -1]; row1 [0, (masked)]
    # raw advantages over valid tokens: [-1, -1, -1]; all equal -> normalised to 0
    assert out.pg.item() == pytest.approx(0.0, abs=1e-6)
    assert out.kl.item() == pytest.approx(0.0, abs=1e-7)
    # value loss: ((0+1)^2 + (0+1)^2 + (1-0)^2) / batch 2 = 1.5
    assert out.value.item() == pytest.approx(1.5)
    assert out.total.item() == pytest.approx(0.5 * 1.5)
    assert out.entropy.item() == pytest.approx(math.log(2), abs=1e-6)
    out.total.backward()
    assert values.grad is not None and logits.grad is not None


def test_policy_gradient_sign_and_scale():
    # One step: raw advantages [+1, -1] normalise to [+1, -1]; pg = -(logp_a * A) summed / batch.
    logits = torch.tensor([[[0.0, 0.0]], [[0.0, 0.0]]], requires_grad=True)
    actions = torch.tensor([[0], [0]])
    rewards = torch.tensor([[1.0], [-1.0]])
    mask = torch.ones(2, 1, dtype=torch.bool)
    out = rl_loss(logits, logits.detach(), torch.zeros(2, 1), actions, rewards, mask, alpha=0.0, value_coef=0.0)
    assert out.pg.item() == pytest.approx(-(math.log(0.5) * 1 + math.log(0.5) * -1) / 2, abs=1e-5)
    out.total.backward()
    # Gradient ascent on the good sequence: its action's logit gets a negative gradient (loss falls as it rises).
    assert logits.grad[0, 0, 0] < 0 < logits.grad[1, 0, 0]


def two_plans(seed: int):
    """Two 3-token plans over a 4-token vocabulary: logits, reference logits, actions, rewards, mask, and
    rl_loss settings with no value term and no whitening."""
    torch.manual_seed(seed)
    logits, ref = torch.randn(2, 3, 4, requires_grad=True), torch.randn(2, 3, 4)
    actions = torch.tensor([[0, 1, 2], [3, 2, 1]])
    rewards, mask = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -2.0]]), torch.ones(2, 3, dtype=torch.bool)
    kw = dict(alpha=0.5, value_coef=0.0, baseline="value", advantage_norm="none")
    return logits, ref, actions, rewards, mask, kw


def test_pg_mask_leaves_tokens_out_of_the_policy_gradient_only():
    logits, ref, actions, rewards, mask, kw = two_plans(0)
    full = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, **kw)
    keep = torch.tensor([[True, False, True], [False, True, True]])
    part = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, pg_mask=keep, **kw)
    logp = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    returns = torch.tensor([[-1.0, -1.0, 0.0], [-2.0, -2.0, -2.0]])  # rewards to go, gamma 1
    assert part.pg.item() == pytest.approx(-(logp * returns * keep).sum().item() / 2, abs=1e-5)
    assert part.pg.item() != pytest.approx(full.pg.item(), abs=1e-3)
    assert part.kl.item() == full.kl.item()
    none = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, pg_mask=torch.zeros_like(keep), **kw)
    assert none.pg.item() == 0.0


def test_truncated_importance_weights():
    logits = torch.zeros(1, 2, 2)
    actions = torch.tensor([[0, 0]])
    rewards = torch.tensor([[1.0, -1.0]])
    mask = torch.ones(1, 2, dtype=torch.bool)
    behaviour = torch.log(torch.tensor([[0.1, 0.9]]))  # ratios 5.0 and 0.556
    out = rl_loss(logits, logits, torch.zeros(1, 2), actions, rewards, mask, alpha=0.0,
                  behaviour_logprobs=behaviour, importance_clip=2.0)
    assert out.importance_weight_mean.item() == pytest.approx((2.0 + 0.5 / 0.9) / 2, abs=1e-5)


def test_exact_kl_gradient_is_the_closed_form_and_zero_at_the_reference():
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 7, dtype=torch.float64, requires_grad=True)
    ref = torch.randn(2, 3, 7, dtype=torch.float64)
    actions = torch.zeros(2, 3, dtype=torch.int64)
    ours = torch.autograd.grad(kl_to_reference(logits, ref, actions, "exact").sum(), logits)[0]
    logp, logq = torch.log_softmax(logits, -1), torch.log_softmax(ref, -1)
    autograd = torch.autograd.grad((logp.exp() * (logp - logq)).sum(), logits)[0]
    torch.testing.assert_close(ours, autograd)
    same = torch.randn(4, 5, 634, requires_grad=True)  # float32, a vocabulary of the built-in size
    grad = torch.autograd.grad(kl_to_reference(same, same.detach().clone(), actions, "exact").sum(), same)[0]
    assert float(grad.abs().max()) == 0.0, "at pi = pi_ref the KL moves nothing, not even by rounding"


def test_counterfactual_rows_are_the_expected_gain_over_each_positions_alternatives():
    torch.manual_seed(1)
    logits = torch.randn(2, 3, 5, requires_grad=True)
    logp_all = torch.log_softmax(logits, -1)
    # row 0: three alternatives at position 1 (token 0 costs 1 more), row 1: two at position 2, one padded entry
    positions = torch.tensor([[1, 1, 1], [2, 2, 0]])
    token_ids = torch.tensor([[0, 2, 4], [1, 3, 0]])
    deltas = torch.tensor([[-1.0, 0.0, 0.0], [0.0, -0.5, 7.0]])
    valid = torch.tensor([[True, True, True], [True, True, False]])
    got = counterfactual_rows(logp_all, positions, token_ids, deltas, valid)
    p = logp_all.exp().detach()
    p0 = p[0, 1, [0, 2, 4]]
    b0 = (p0 * deltas[0]).sum() / p0.sum()
    p1 = p[1, 2, [1, 3]]
    b1 = (p1 * deltas[1, :2]).sum() / p1.sum()
    assert got[0].item() == pytest.approx((p0 * (deltas[0] - b0)).sum().item(), abs=1e-6)
    assert got[1].item() == pytest.approx((p1 * (deltas[1, :2] - b1)).sum().item(), abs=1e-6)
    got.sum().backward()  # ascending it moves mass off the costly alternatives, and nowhere else
    g = logits.grad
    assert g[0, 1, 0] < 0 < g[0, 1, 2] and g[1, 2, 3] < 0 < g[1, 2, 1]
    assert g[0, 0].abs().max() == 0 and g[1, 0].abs().max() == 0 and g[0, 2].abs().max() == 0


def test_the_target_form_moves_a_cheaper_value_the_policy_all_but_rules_out():
    """eta > 0: the gradient toward pi~ exp(dr / eta) by hand; equal reward changes give exactly zero; and where the
    expected form's push on a value of probability ~1e-4 is ~1e-4, the target's is over a hundred times that."""
    logits = torch.zeros(1, 2, 6)
    logits[0, 1, 0] = 9.0  # the policy's favourite at position 1 is token 0, token 3 is all but ruled out
    logits.requires_grad_(True)
    positions, token_ids = torch.tensor([[1, 1, 1]]), torch.tensor([[0, 2, 3]])
    deltas, valid = torch.tensor([[0.0, 0.0, 0.5]]), torch.ones(1, 3, dtype=torch.bool)
    eta = 0.1
    got = counterfactual_rows(torch.log_softmax(logits, -1), positions, token_ids, deltas, valid, eta=eta)
    got.sum().backward()
    p = torch.softmax(logits.detach()[0, 1], -1)
    own = p[[0, 2, 3]] / p[[0, 2, 3]].sum()
    q = own * torch.exp(deltas[0] / eta)
    q = q / q.sum()
    coef = torch.zeros(6)
    coef[[0, 2, 3]] = q - own  # d/dz of sum_v c_v log softmax(z)_v = c - p * sum(c)
    want = coef - p * coef.sum()
    assert torch.allclose(logits.grad[0, 1], want, atol=1e-6)
    assert logits.grad[0, 0].abs().max() == 0
    push = float(logits.grad[0, 1, 3])
    assert push > 0.01 and float(logits.grad[0, 1, 0]) < -0.01
    expected = torch.zeros_like(logits, requires_grad=True)
    counterfactual_rows(torch.log_softmax(logits.detach() + expected, -1), positions, token_ids, deltas,
                        valid).sum().backward()
    assert 0 < 100 * float(expected.grad[0, 1, 3]) < push, "the expected form hardly moves it"
    flat = torch.zeros_like(logits, requires_grad=True)
    counterfactual_rows(torch.log_softmax(logits.detach() + flat, -1), positions, token_ids, torch.zeros(1, 3),
                        valid, eta=eta).sum().backward()
    assert float(flat.grad.abs().max()) == 0.0


def test_the_counterfactual_term_adds_to_the_policy_gradient_and_vanishes_without_reward_changes():
    logits, ref, actions, rewards, mask, kw = two_plans(2)
    alts = (torch.tensor([[0, 0], [1, 1]]), torch.tensor([[0, 3], [2, 1]]), torch.tensor([[0.0, -1.0], [0.0, 0.5]]),
            torch.ones(2, 2, dtype=torch.bool))
    plain = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, **kw)
    off = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, counterfactual=0.0, alternatives=alts, **kw)
    on = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, counterfactual=2.0, alternatives=alts, **kw)
    flat = rl_loss(logits, ref, torch.zeros(2, 3), actions, rewards, mask, counterfactual=2.0,
                   alternatives=alts[:2] + (torch.zeros(2, 2), alts[3]), **kw)
    extra = counterfactual_rows(torch.log_softmax(logits, -1), *alts).sum() / 2
    assert off.pg.item() == plain.pg.item() == flat.pg.item()
    assert on.pg.item() == pytest.approx(plain.pg.item() - 2.0 * extra.item(), abs=1e-6)
    assert on.kl.item() == plain.kl.item()


def test_a_median_row_trains_through_its_alternatives_and_the_kl_only():
    """Rows not sampled (actor.median_plans) leave the sampled rows' whitened advantages, the policy gradient and the
    value loss as they were, and add their counterfactual term and their KL."""
    logits, ref, actions, rewards, mask, _ = two_plans(3)
    kw = dict(alpha=0.5, value_coef=1.0, baseline="group", advantage_norm="batch", group=torch.tensor([0, 0, 1]),
              waypoint_ends=torch.tensor([[1], [1], [1]]), waypoint_ends_valid=torch.ones(3, 1, dtype=torch.bool))
    values = torch.randn(3, 3)
    all_logits = torch.cat([logits.detach(), torch.randn(1, 3, 4)])
    rest = (torch.cat([ref, torch.randn(1, 3, 4)]), values, torch.cat([actions, actions[:1]]),
            torch.cat([rewards, torch.tensor([[5.0, 0.0, 0.0]])]), torch.cat([mask, mask[:1]]))
    sampled = torch.tensor([True, True, False])
    pair = rl_loss(logits, ref, values[:2], actions, rewards, mask,
                   **{**kw, "group": kw["group"][:2], "waypoint_ends": kw["waypoint_ends"][:2],
                      "waypoint_ends_valid": kw["waypoint_ends_valid"][:2]})
    ids = (torch.tensor([[0, 0], [0, 0], [1, 1]]), torch.tensor([[1, 2], [1, 2], [3, 2]]))
    none = (torch.zeros(3, 2), torch.zeros(3, 2, dtype=torch.bool))
    priced_alts = (torch.tensor([[0.0, 0.0], [0.0, 0.0], [-1.0, 0.0]]), torch.tensor([[False] * 2] * 2 + [[True] * 2]))

    def run(alts, flag=sampled):
        leaf = all_logits.clone().requires_grad_(True)
        out = rl_loss(leaf, *rest, sampled=flag, counterfactual=1.0, alternatives=ids + alts, **kw)
        out.total.backward()
        return out, leaf.grad

    quiet, g_quiet = run(none)
    assert torch.allclose(quiet.pg_rows[:2] * 3, pair.pg_rows * 2, atol=1e-6) and quiet.pg_rows[2] == 0
    assert quiet.value.item() * 3 == pytest.approx(pair.value.item() * 2, rel=1e-5)
    assert quiet.kl.item() * 3 > pair.kl.item() * 2 and g_quiet[2].abs().max() > 0  # the median row's KL counts
    priced, g_priced = run(priced_alts)
    extra = g_priced - g_quiet  # only the median row's alternatives' position moves: mass off the costly token 3
    assert extra[2, 1, 3] > 0 > extra[2, 1, 2] and extra[:2].abs().max() == 0 and extra[2, [0, 2]].abs().max() == 0
    unflagged, _ = run(none, None)  # as a sample, its zero advantages would join the whitening and the value loss
    assert not torch.allclose(unflagged.pg_rows[:2], quiet.pg_rows[:2]) and unflagged.value != quiet.value
