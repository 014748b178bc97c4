"""The RLFT update, process-free: REINFORCE + value baseline + KL to the frozen SFT reference."""
from __future__ import annotations

import copy
import time
import torch
from torch import nn

from magnified.config import Config
from magnified.rl.loss import Rows, rl_loss
from magnified.rl.batch import RLBatch, rl_lr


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


class RLForward(nn.Module):
    """The trained pass as one module (what DDP wraps): teacher-forced logits (B, L, V) and V_phi(s_t) (B, L).

    V_phi reads detached decoder states: the value loss trains the head only, so its scale (returns of
    several units) never swamps the policy gradient under one norm clip."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, images, prompt_ids, prompt_mask, actions) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.policy(images, prompt_ids, prompt_mask, actions)
        return out.logits, self.policy.value_head(out.hidden.detach()).squeeze(-1)  # (B, L, V), (B, L)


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
        self.train_forward: nn.Module = RLForward(policy)  # under torchrun, its DDP wrapper

    def step(self, batch: RLBatch, rows: Rows | None = None) -> dict[str, float]:
        """Train on one batch (rows: it is this rank's share of a data-parallel batch, see rl_loss); returns
        loss terms, grad norm, learning rate and the time split [s]."""
        cfg, dev = self.cfg, self.policy.device
        batch = batch.to(dev)
        lr = rl_lr(self.step_count, cfg)
        policy_group, value_group = self.optimizer.param_groups
        policy_group["lr"] = lr
        value_group["lr"] = cfg.rl.value_lr if cfg.rl.value_lr > 0 else lr
        self.policy.train()
        # bf16 autocast for the HF backend on CUDA; the loss itself runs in float32
        autocast = torch.autocast("cuda", dtype=torch.bfloat16,
                                  enabled=dev.type == "cuda" and self.policy.backend == "hf")
        t0 = time.perf_counter()
        with torch.no_grad(), autocast:
            ref_out = self.reference(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions)
        t1 = time.perf_counter()
        with autocast:
            logits, values = self.train_forward(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions)
        t2 = time.perf_counter()
        loss = rl_loss(logits, ref_out.logits, values, batch.actions, batch.rewards, batch.mask,
                       alpha=cfg.rl.alpha, gamma=cfg.rl.gamma, value_coef=cfg.rl.value_coef,
                       kl_estimator=cfg.rl.kl_estimator, behaviour_logprobs=batch.behaviour_logprobs,
                       importance_clip=cfg.rl.importance_clip, temperature=cfg.rl.temperature,
                       baseline=cfg.rl.baseline, advantage_norm=cfg.rl.advantage_norm, group=batch.group,
                       waypoint_ends=batch.waypoint_ends, waypoint_ends_valid=batch.waypoint_ends_valid, rows=rows)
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
