"""The RLFT batch: rollouts stacked into right-padded tensors, and the RL learning-rate schedule."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from magnified.config import Config
from magnified.io.rollout import RolloutData


@dataclass(frozen=True)
class RLBatch:
    """Padded tensors of B rollouts.

    images (B, H, W, 3) uint8; prompt_ids (B, P) int64, prompt_mask (B, P) bool (right-padded)
    actions (B, L) int64 output tokens; mask (B, L) bool up to and including EOS
    rewards (B, L) float32 per-token rewards; behaviour_logprobs (B, L) float32 sampling log-probs
    policy_versions (B,) int64
    group (B,) int64: rows sampled for one scene share it (a row without a group id is a group of its own)
    waypoint_ends (B, K) int64 and waypoint_ends_valid (B, K) bool: the token of each waypoint's reward
    alt_positions, alt_token_ids (B, M) int64, alt_reward_deltas (B, M) float32, alt_valid (B, M) bool: each row's
    counterfactual integer tokens (RolloutData.alt_*), right-padded
    sampled (B,) bool: the row's plan was sampled; a median plan (RolloutData.decoding "median") trains through its
    alternatives and the KL only
    """

    images: torch.Tensor
    prompt_ids: torch.Tensor
    prompt_mask: torch.Tensor
    actions: torch.Tensor
    mask: torch.Tensor
    rewards: torch.Tensor
    behaviour_logprobs: torch.Tensor
    policy_versions: torch.Tensor
    group: torch.Tensor
    waypoint_ends: torch.Tensor
    waypoint_ends_valid: torch.Tensor
    alt_positions: torch.Tensor
    alt_token_ids: torch.Tensor
    alt_reward_deltas: torch.Tensor
    alt_valid: torch.Tensor
    sampled: torch.Tensor

    def to(self, device) -> "RLBatch":
        return RLBatch(**{k: v.to(device) for k, v in self.__dict__.items()})


def rollouts_to_batch(rollouts: list[RolloutData], pad_id: int) -> RLBatch:
    """Stack rollouts into right-padded tensors (rasters must share one size)."""
    b = len(rollouts)
    p = max(len(r.prompt_ids) for r in rollouts)
    t = max(len(r.output_ids) for r in rollouts)
    prompt = np.full((b, p), pad_id, np.int64)
    pmask = np.zeros((b, p), bool)
    actions = np.full((b, t), pad_id, np.int64)
    mask = np.zeros((b, t), bool)
    rewards = np.zeros((b, t), np.float32)
    blogp = np.zeros((b, t), np.float32)
    for i, r in enumerate(rollouts):
        prompt[i, :len(r.prompt_ids)] = r.prompt_ids
        pmask[i, :len(r.prompt_ids)] = True
        n = len(r.output_ids)
        actions[i, :n], mask[i, :n] = r.output_ids, True
        rewards[i, :n], blogp[i, :n] = r.token_rewards, r.sample_logprobs
    k = max([len(r.waypoint_token_ends) for r in rollouts] + [1])
    ends, ends_ok = np.zeros((b, k), np.int64), np.zeros((b, k), bool)
    for i, r in enumerate(rollouts):
        ends[i, :len(r.waypoint_token_ends)], ends_ok[i, :len(r.waypoint_token_ends)] = r.waypoint_token_ends, True
    m = max([len(r.alt_positions) for r in rollouts] + [1])
    alt_pos, alt_ids = np.zeros((b, m), np.int64), np.zeros((b, m), np.int64)
    alt_delta, alt_ok = np.zeros((b, m), np.float32), np.zeros((b, m), bool)
    for i, r in enumerate(rollouts):
        n = len(r.alt_positions)
        alt_pos[i, :n], alt_ids[i, :n], alt_delta[i, :n] = r.alt_positions, r.alt_token_ids, r.alt_reward_deltas
        alt_ok[i, :n] = True
    names: dict[str, int] = {}
    sampled = [r.decoding != "median" for r in rollouts]
    # a median plan is never part of its scene's group of samples: a group of its own
    group = np.array([names.setdefault(r.group_id if r.group_id and s else f"row {i}", len(names))
                      for i, (r, s) in enumerate(zip(rollouts, sampled))])
    images = np.stack([r.raster for r in rollouts])
    return RLBatch(
        images=torch.from_numpy(images), prompt_ids=torch.from_numpy(prompt), prompt_mask=torch.from_numpy(pmask),
        actions=torch.from_numpy(actions), mask=torch.from_numpy(mask), rewards=torch.from_numpy(rewards),
        behaviour_logprobs=torch.from_numpy(blogp),
        policy_versions=torch.tensor([r.policy_version for r in rollouts], dtype=torch.int64),
        group=torch.from_numpy(group.astype(np.int64)), waypoint_ends=torch.from_numpy(ends),
        waypoint_ends_valid=torch.from_numpy(ends_ok), alt_positions=torch.from_numpy(alt_pos),
        alt_token_ids=torch.from_numpy(alt_ids), alt_reward_deltas=torch.from_numpy(alt_delta),
        alt_valid=torch.from_numpy(alt_ok),
        sampled=torch.tensor(sampled, dtype=torch.bool),
    )


def rl_lr(step: int, cfg: Config) -> float:
    """Linear warm-up over the first warmup_frac of the steps, then constant (docs/design.md)."""
    warm = max(1, int(round(cfg.rl.warmup_frac * cfg.rl.steps)))
    return cfg.rl.lr_peak * min(1.0, (step + 1) / warm)


def shuffle_rewards(rollouts: list[RolloutData], rng: np.random.Generator) -> list[RolloutData]:
    """The shuffled-reward control (reward.shuffle): plan i trains on plan perm[i]'s token rewards, re-cut to its
    own length. A longer source's tail is summed onto the last token, so every plan's total reward is kept and
    the batch's rewards keep their scale; only the link between a plan and its reward is broken. A plan's
    counterfactual reward changes are permuted among its own alternatives, which breaks their link to the tokens
    the same way."""
    perm = rng.permutation(len(rollouts))
    out = []
    for r, j in zip(rollouts, perm):
        src, n = rollouts[j].token_rewards, len(r.output_ids)
        rewards = np.zeros(n, np.float32)  # (L_i,)
        m = min(n, len(src))
        rewards[:m] = src[:m]
        if len(src) > n and n > 0:
            rewards[-1] += src[n:].sum()
        out.append(dataclasses.replace(r, token_rewards=rewards, alt_reward_deltas=rng.permutation(r.alt_reward_deltas)))
    return out
