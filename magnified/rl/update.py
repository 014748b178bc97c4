"""RLFT learner math, process-free: rollouts -> padded batch -> REINFORCE + baseline + KL update."""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import numpy as np
import torch

from magnified.config import Config
from magnified.rl.loss import rl_loss
from magnified.io.rollout import RolloutData


@dataclass(frozen=True)
class RLBatch:
    """Padded tensors of B rollouts.

    images (B, H, W, 3) uint8; prompt_ids (B, P) int64, prompt_mask (B, P) bool (right-padded)
    actions (B, L) int64 output tokens; mask (B, L) bool up to and including EOS
    rewards (B, L) float32 per-token rewards; behaviour_logprobs (B, L) float32 sampling log-probs
    policy_versions (B,) int64
    """

    images: torch.Tensor
    prompt_ids: torch.Tensor
    prompt_mask: torch.Tensor
    actions: torch.Tensor
    mask: torch.Tensor
    rewards: torch.Tensor
    behaviour_logprobs: torch.Tensor
    policy_versions: torch.Tensor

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
    images = np.stack([r.raster for r in rollouts])
    return RLBatch(
        images=torch.from_numpy(images), prompt_ids=torch.from_numpy(prompt), prompt_mask=torch.from_numpy(pmask),
        actions=torch.from_numpy(actions), mask=torch.from_numpy(mask), rewards=torch.from_numpy(rewards),
        behaviour_logprobs=torch.from_numpy(blogp),
        policy_versions=torch.tensor([r.policy_version for r in rollouts], dtype=torch.int64),
    )


def rl_lr(step: int, cfg: Config) -> float:
    """Linear warm-up over the first warmup_frac of the steps, then constant (DESIGN.md)."""
    warm = max(1, int(round(cfg.rl.warmup_frac * cfg.rl.steps)))
    return cfg.rl.lr_peak * min(1.0, (step + 1) / warm)


def reset_value_head(policy: torch.nn.Module) -> None:
    """Re-initialise the value head: RLFT starts with a fresh baseline (the SFT head never trained)."""
    head = getattr(policy, "value_head", None)
    if head is None:
        raise AttributeError(f"{type(policy).__name__} has no value_head")
    for m in head.modules():
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()


def frozen_copy(policy: torch.nn.Module) -> torch.nn.Module:
    """The frozen reference pi_ref: a copy with no gradients, in eval mode."""
    ref = copy.deepcopy(policy)
    ref.eval()
    for p in ref.parameters():
        p.requires_grad_(False)
    return ref


class RLFTLearner:
    """One REINFORCE + value baseline + KL update per `step(batch)`; knows nothing of processes."""

    def __init__(self, policy, reference, cfg: Config, step: int = 0):
        self.policy, self.reference, self.cfg, self.step_count = policy, reference, cfg, step
        head = {id(p) for p in policy.value_head.parameters()}
        self.value_params = [p for p in policy.value_head.parameters() if p.requires_grad]
        self.policy_params = [p for p in policy.parameters() if p.requires_grad and id(p) not in head]
        # The policy and the value head are clipped separately (see step).
        # Two groups: the policy follows rl_lr's schedule; the value head, fresh at the start of RLFT,
        # learns at rl.value_lr from the first step, so the baseline is useful within a short budget.
        self.optimizer = torch.optim.AdamW([{"params": self.policy_params}, {"params": self.value_params}],
                                           lr=rl_lr(step, cfg), weight_decay=0.0)

    def step(self, batch: RLBatch) -> dict[str, float]:
        """Train on one batch; returns loss terms, grad norm, learning rate and the time split [s]."""
        cfg, dev = self.cfg, self.policy.device
        batch = batch.to(dev)
        lr = rl_lr(self.step_count, cfg)
        policy_group, value_group = self.optimizer.param_groups
        policy_group["lr"] = lr
        value_group["lr"] = cfg.rl.value_lr if cfg.rl.value_lr > 0 else lr
        self.policy.train()
        t0 = time.perf_counter()
        with torch.no_grad():
            ref_out = self.reference(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions)
        t1 = time.perf_counter()
        out = self.policy(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions)
        # V_phi reads detached decoder states: the value loss trains the head only, so its scale
        # (returns of several units) never swamps the policy gradient under one norm clip.
        values = self.policy.value_head(out.hidden.detach()).squeeze(-1)  # (B, L)
        t2 = time.perf_counter()
        loss = rl_loss(out.logits, ref_out.logits, values, batch.actions, batch.rewards, batch.mask,
                       alpha=cfg.rl.alpha, gamma=cfg.rl.gamma, value_coef=cfg.rl.value_coef,
                       kl_estimator=cfg.rl.kl_estimator, behaviour_logprobs=batch.behaviour_logprobs,
                       importance_clip=cfg.rl.importance_clip)
        t3 = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        loss.total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy_params, cfg.rl.grad_clip)
        value_grad_norm = torch.nn.utils.clip_grad_norm_(self.value_params, cfg.rl.grad_clip)
        self.optimizer.step()
        t4 = time.perf_counter()
        self.step_count += 1
        stats = loss.scalars()
        stats.update(grad_norm=float(grad_norm), value_grad_norm=float(value_grad_norm), lr=lr, time_reference_s=t1 - t0, time_forward_s=t2 - t1,
                     time_loss_s=t3 - t2, time_backward_s=t4 - t3)
        return stats
