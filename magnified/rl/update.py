"""The RLFT update, process-free: REINFORCE + value baseline + KL to the frozen SFT reference."""
from __future__ import annotations

import copy
import time

import torch
from torch import nn

from magnified.config import Config
from magnified.inputs.tokenizer import fraction_tokens
from magnified.rl.loss import Rows
from magnified.rl.batch import RLBatch, rl_lr
from magnified.rl.diagnostics import grad_cosine, halves
from magnified.rl.loss import RLLoss, rl_loss


def reset_value_head(policy: torch.nn.Module) -> None:
    """Re-initialise the value head with the model's own init: RLFT starts with a fresh baseline (the SFT
    head never trained), near V = 0."""
    if getattr(policy, "value_head", None) is None:
        raise AttributeError(f"{type(policy).__name__} has no value_head")
    policy.init_value_head()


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
    several units) never swamps the policy gradient under one norm clip. `shared` is what the reference
    computed for both models (rl.freeze's frozen part, the grammar's mask)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, images, prompt_ids, prompt_mask, actions, policy_grad: bool = True,
                **shared) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.set_grad_enabled(policy_grad):  # off while the value head warms up
            out = self.policy(images, prompt_ids, prompt_mask, actions, **shared)
        return out.logits, self.policy.value_head(out.hidden.detach()).squeeze(-1)  # (B, L, V), (B, L)


def freeze_part(policy: torch.nn.Module, reference: torch.nn.Module, part: str) -> None:
    """rl.freeze: fix `part` of the policy. The reference computes that part for both models, so it must hold
    the same weights there (a policy trained with another rl.freeze does not)."""
    mine, theirs = policy.frozen_parameters(part), reference.frozen_parameters(part)
    if len(mine) != len(theirs) or any(not torch.equal(a, b.to(a.device)) for a, b in zip(mine, theirs)):
        raise ValueError(f"rl.freeze = {part}: the policy's {part} differs from the reference's "
                         "(was it trained with another rl.freeze?)")
    for p in mine:
        p.requires_grad_(False)


class RLFTLearner:
    """One REINFORCE + value baseline + KL update per `step(batch)`; knows nothing of processes.

    The first rl.value_warmup_steps steps train the value head only (the policy, still the reference,
    samples the batches); the policy's learning-rate schedule starts after them."""

    def __init__(self, policy, reference, cfg: Config, step: int = 0, tokenizer=None):
        self.policy, self.reference, self.cfg, self.step_count = policy, reference, cfg, step
        self.pg_skip = None  # (V,) bool: tokens the policy gradient leaves out (rl.pg_tokens)
        if cfg.rl.pg_tokens == "none" and cfg.rl.counterfactual <= 0:
            raise ValueError("rl.pg_tokens = none leaves only the KL to train: set rl.counterfactual > 0")
        if cfg.rl.counterfactual_eta > 0 and cfg.rl.counterfactual <= 0:
            raise ValueError("rl.counterfactual_eta shapes rl.counterfactual's term, which is off: set rl.counterfactual > 0")
        if cfg.rl.pg_tokens != "all":
            if tokenizer is None:
                raise ValueError(f"rl.pg_tokens = {cfg.rl.pg_tokens} needs the tokenizer, to find the fraction tokens")
            skip = fraction_tokens(tokenizer) | (cfg.rl.pg_tokens == "none")  # none: every token
            self.pg_skip = torch.from_numpy(skip).to(policy.device)
        if cfg.rl.freeze != "none":
            freeze_part(policy, reference, cfg.rl.freeze)
        head = {id(p) for p in policy.value_head.parameters()}
        self.value_params = [p for p in policy.value_head.parameters() if p.requires_grad]
        self.policy_params = [p for p in policy.parameters() if p.requires_grad and id(p) not in head]
        # The policy and the value head are clipped separately (see step).
        # Two groups: the policy follows rl_lr's schedule; the value head, fresh at the start of RLFT,
        # learns at rl.value_lr from the first step, so the baseline is useful within a short budget.
        self.optimizer = torch.optim.AdamW([{"params": self.policy_params}, {"params": self.value_params}],
                                           lr=rl_lr(step, cfg), weight_decay=0.0)
        self.train_forward: nn.Module = RLForward(policy)  # under torchrun, its DDP wrapper

    def reference_pass(self, batch: RLBatch, warming: bool) -> tuple[dict, torch.Tensor | None]:
        """(what the policy's forward reuses, the reference's logits on the batch's actions), without gradients.
        The reference computes what both models share once: the frozen part on each distinct input and the
        grammar's mask along the actions. While warming there are no reference logits: the policy is the reference."""
        with torch.no_grad():
            shared = self.reference.shared_pass(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions,
                                                self.cfg.rl.freeze)
            kw = {} if shared is None else {"shared": shared}
            if warming:
                return kw, None
            return kw, self.reference(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions, **kw).logits

    def loss(self, logits, ref_logits, values, batch: RLBatch, rows: Rows | None = None) -> RLLoss:
        """rl_loss on a batch's forward outputs with this learner's rl settings."""
        cfg = self.cfg
        return rl_loss(logits, ref_logits, values, batch.actions, batch.rewards, batch.mask,
                       alpha=cfg.rl.alpha, gamma=cfg.rl.gamma, value_coef=cfg.rl.value_coef,
                       kl_estimator=cfg.rl.kl_estimator, behaviour_logprobs=batch.behaviour_logprobs,
                       importance_clip=cfg.rl.importance_clip, temperature=cfg.rl.temperature,
                       baseline=cfg.rl.baseline, advantage_norm=cfg.rl.advantage_norm, group=batch.group,
                       waypoint_ends=batch.waypoint_ends, waypoint_ends_valid=batch.waypoint_ends_valid, rows=rows,
                       pg_mask=None if self.pg_skip is None else ~self.pg_skip[batch.actions], sampled=batch.sampled,
                       counterfactual=cfg.rl.counterfactual, counterfactual_eta=cfg.rl.counterfactual_eta,
                       alternatives=(batch.alt_positions, batch.alt_token_ids, batch.alt_reward_deltas, batch.alt_valid))

    def step(self, batch: RLBatch, rows: Rows | None = None) -> dict[str, float]:
        """Train on one batch (rows: it is this rank's share of a data-parallel batch, see rl_loss); returns
        loss terms, grad norm, learning rate, diagnostics and the time split [s]."""
        cfg, dev = self.cfg, self.policy.device
        batch = batch.to(dev)
        warming = self.step_count < cfg.rl.value_warmup_steps
        lr = 0.0 if warming else rl_lr(self.step_count - cfg.rl.value_warmup_steps, cfg)
        policy_group, value_group = self.optimizer.param_groups
        policy_group["lr"] = lr
        value_group["lr"] = cfg.rl.value_lr if cfg.rl.value_lr > 0 else (cfg.rl.lr_peak if warming else lr)
        self.policy.train()
        # bf16 autocast for the HF backend on CUDA; the loss itself runs in float32
        autocast = torch.autocast("cuda", dtype=torch.bfloat16,
                                  enabled=dev.type == "cuda" and self.policy.backend == "hf")
        t0 = time.perf_counter()
        with autocast:
            shared, ref_logits = self.reference_pass(batch, warming)
        t1 = time.perf_counter()
        with autocast:
            logits, values = self.train_forward(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions,
                                                policy_grad=not warming, **shared)
        ref_logits = logits if ref_logits is None else ref_logits
        t2 = time.perf_counter()
        loss = self.loss(logits, ref_logits, values, batch, rows)
        t3 = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        every = cfg.rl.diagnostics_every
        diagnostics = {}
        # Not under torchrun: DDP reduces gradients once per forward, not per partial backward.
        if not warming and rows is None and every and self.step_count % every == 0 and len(batch.group) > 1:
            diagnostics = self.backward_with_diagnostics(loss, batch.group)
        else:
            loss.total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy_params, cfg.rl.grad_clip)
        value_grad_norm = torch.nn.utils.clip_grad_norm_(self.value_params, cfg.rl.grad_clip)
        self.optimizer.step()
        t4 = time.perf_counter()
        self.step_count += 1
        stats = loss.scalars()
        stats.update(grad_norm=float(grad_norm), value_grad_norm=float(value_grad_norm), lr=lr,
                     value_warmup=float(warming), **diagnostics, time_reference_s=t1 - t0, time_forward_s=t2 - t1,
                     time_loss_s=t3 - t2, time_backward_s=t4 - t3)
        return stats

    def backward_with_diagnostics(self, loss: RLLoss, group: torch.Tensor) -> dict[str, float]:
        """The same gradients as loss.total.backward(), in three passes: the policy-gradient term of each half
        of the batch (halves keep groups whole), then the KL and value terms. Returns the cosine between the
        halves' policy gradients (near 1: the batch agrees on a direction; near 0: noise) and their norm."""
        a, b = halves(group)
        w = 1.0 - self.cfg.rl.alpha

        def grads() -> list[torch.Tensor]:
            return [torch.zeros_like(p) if p.grad is None else p.grad.detach().clone() for p in self.policy_params]

        (w * loss.pg_rows[a].sum()).backward(retain_graph=True)
        g_a = grads()
        (w * loss.pg_rows[b].sum()).backward(retain_graph=True)
        g_b = [g - ga for g, ga in zip(grads(), g_a)]
        loss.penalty.backward()
        norm = sum(float(((x + y).double() ** 2).sum()) for x, y in zip(g_a, g_b)) ** 0.5
        return {"diag_pg_cosine_halves": grad_cosine(g_a, g_b), "diag_pg_grad_norm": norm}
