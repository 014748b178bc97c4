"""The RLFT learner math on a tiny policy: batching, a step that learns, the frozen reference."""
import dataclasses

import numpy as np
import pytest
import torch

from magnified.rl.batch import rl_lr, rollouts_to_batch, shuffle_rewards
from magnified.rl.update import RLFTLearner, frozen_copy, reset_value_head
from magnified.config import load_config
from magnified.policy.registry import build_policy
from magnified.io.rollout import RolloutData
from magnified.inputs.tokenizer import build_tokenizer


@pytest.fixture(scope="module")
def tiny():
    cfg = load_config("configs/tiny.toml")
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    return cfg, tok, build_policy(cfg, tok, device="cpu")


def make_rollout(rng, vocab, length, reward_on_first, version=0):
    rewards = np.zeros(length, np.float32)
    rewards[-1] = reward_on_first
    return RolloutData(run="r", actor_id="a", policy_version=version, scene_id="s", time_index=10, seed=0,
                       raster=rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                       prompt_ids=rng.integers(0, vocab, 12), output_ids=rng.integers(0, vocab, length),
                       sample_logprobs=-np.ones(length), token_rewards=rewards, waypoints=np.zeros((1, 2)),
                       overlap_counts=np.zeros(1), offroad=np.zeros(1), parse_ok=True)


def test_batch_padding_and_masks(tiny):
    cfg, tok, _ = tiny
    rng = np.random.default_rng(0)
    rs = [make_rollout(rng, tok.vocab_size, n, 1.0) for n in (3, 5)]
    b = rollouts_to_batch(rs, tok.pad_id)
    assert b.actions.shape == (2, 5) and b.mask.sum().item() == 8
    assert (b.actions[0, 3:] == tok.pad_id).all() and not b.mask[0, 3:].any()
    assert torch.equal(b.actions[1], torch.as_tensor(rs[1].output_ids, dtype=torch.int64))


def test_rl_step_raises_good_sequence_and_keeps_reference_frozen(tiny):
    cfg, tok, policy = tiny
    rng = np.random.default_rng(1)
    good = make_rollout(rng, tok.vocab_size, 6, +1.0)
    bad = make_rollout(rng, tok.vocab_size, 6, -1.0)
    batch = rollouts_to_batch([good, bad], tok.pad_id)
    reset_value_head(policy)
    ref = frozen_copy(policy)
    ref_before = [p.clone() for p in ref.parameters()]
    learner = RLFTLearner(policy, ref, cfg)

    def seq_logp(b):
        with torch.no_grad():
            out = policy(b.images, b.prompt_ids, b.prompt_mask, b.actions)
            return (out.logprobs_of(b.actions) * b.mask).sum(-1)

    before = seq_logp(batch)
    for _ in range(5):
        stats = learner.step(batch)
    after = seq_logp(batch)
    assert after[0] > before[0] and after[1] < before[1]
    assert stats["kl"] > 0 and np.isfinite(stats["total"])
    assert all(torch.equal(a, b) for a, b in zip(ref_before, ref.parameters()))


def test_lr_warmup_then_constant():
    cfg = load_config(None, ["rl.steps=100", "rl.warmup_frac=0.2", "rl.lr_peak=1e-3"])
    assert rl_lr(0, cfg) == pytest.approx(1e-3 / 20)
    assert rl_lr(19, cfg) == pytest.approx(1e-3)
    assert rl_lr(80, cfg) == pytest.approx(1e-3)


def test_shuffled_rewards_keep_each_total_and_break_the_link():
    """reward.shuffle's permutation: the batch's multiset of plan totals is kept, plans keep their own lengths,
    and with distinct rewards some plan trains on another plan's reward."""
    rng = np.random.default_rng(0)
    rollouts = [make_rollout(rng, 40, length, reward_on_first=False) for length in (6, 9, 7, 12, 8, 10)]
    rollouts = [dataclasses.replace(r, token_rewards=np.arange(len(r.output_ids), dtype=np.float32) * -(i + 1))
                for i, r in enumerate(rollouts)]
    out = shuffle_rewards(rollouts, np.random.default_rng(3))
    assert [len(r.token_rewards) for r in out] == [len(r.output_ids) for r in rollouts]
    totals = sorted(float(r.token_rewards.sum()) for r in rollouts)
    assert sorted(float(r.token_rewards.sum()) for r in out) == pytest.approx(totals)
    assert any(not np.isclose(a.token_rewards.sum(), b.token_rewards.sum()) for a, b in zip(rollouts, out))
    assert all(np.array_equal(a.output_ids, b.output_ids) for a, b in zip(rollouts, out))  # only rewards move
