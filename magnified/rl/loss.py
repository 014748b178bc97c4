"""The RLFT loss: REINFORCE with a learned value baseline and a KL penalty to the SFT model."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F

from magnified.rl.advantages import group_advantages, group_normalise, informative_fraction


@dataclass(frozen=True)
class RLLoss:
    """Named terms of one RLFT loss evaluation; `total` is what gets backpropagated.

    total = (1 - alpha) * pg + alpha * kl + value_coef * value, each a per-sequence sum over
    valid tokens averaged over the batch. The rest are detached diagnostics.
    """

    total: torch.Tensor
    pg: torch.Tensor
    kl: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    kl_per_token: torch.Tensor
    mean_return: torch.Tensor
    mean_advantage_raw: torch.Tensor
    importance_weight_mean: torch.Tensor
    informative_groups: float = 0.0  # share of multi-plan groups whose returns differ
    # With their graphs, for the gradient diagnostics: total = (1 - alpha) * pg_rows.sum() + penalty.
    pg_rows: torch.Tensor | None = None  # (B,) each row's share of pg
    penalty: torch.Tensor | None = None  # alpha * kl + value_coef * value

    def scalars(self) -> dict[str, float]:
        return {k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in self.__dict__.items()
                if k not in ("pg_rows", "penalty")}


class Rows(Protocol):
    """This process's rows of a batch that data-parallel ranks share (learner/distributed.py)."""

    def whole(self, x: torch.Tensor | None) -> torch.Tensor | None:
        """(b, ...) this rank's rows -> (B, ...) every rank's rows, in rank order."""

    def mine(self, x: torch.Tensor) -> torch.Tensor:
        """(B, ...) -> (b, ...) this rank's rows."""


def rewards_to_go(rewards: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """Q~_t = sum_{t' >= t} gamma^(t'-t) r_t' over valid tokens.

    rewards (B, L) float, mask (B, L) bool -> (B, L); zero where mask is False.
    """
    r = rewards * mask  # (B, L)
    out = torch.zeros_like(r)
    running = torch.zeros_like(r[:, 0])  # (B,)
    for t in range(r.shape[1] - 1, -1, -1):
        running = r[:, t] + gamma * running
        out[:, t] = running
    return out * mask


def mean_std(x: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (sqrt(var + eps)) of x over the valid entries of the whole batch."""
    n = mask.sum().clamp(min=1)
    mean = (x * mask).sum() / n
    return mean, torch.sqrt((((x - mean) * mask) ** 2).sum() / n + eps)


def normalise(x: torch.Tensor, mask: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """(x - mean) / std over the valid entries of the whole batch; zero elsewhere."""
    mean, std = mean_std(x, mask, eps)
    return (x - mean) / std * mask


def token_logprobs(logits: torch.Tensor, actions: torch.Tensor, temperature: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """log pi_T(a_t | s_t) (B, L) of the taken actions and the full log-softmax (B, L, V), at the sampling
    temperature T: the distribution the actors sampled from and recorded (rl.temperature)."""
    logp_all = F.log_softmax(logits.float() / temperature, dim=-1)  # (B, L, V)
    return logp_all.gather(-1, actions[..., None]).squeeze(-1), logp_all


class ExactKL(torch.autograd.Function):
    """KL(softmax(z) || softmax(z_ref)) per position (..., V) -> (...), with the closed-form gradient
    p (log p - log q - KL) and none for z_ref. It is exactly zero where the two logits are equal: autograd's
    route through log_softmax leaves a rounding residue of about 1e-8 there, which AdamW turns into a step."""

    @staticmethod
    def forward(ctx, logits: torch.Tensor, ref_logits: torch.Tensor) -> torch.Tensor:
        logp = F.log_softmax(logits.float(), dim=-1)  # (..., V)
        diff = logp - F.log_softmax(ref_logits.float(), dim=-1)  # (..., V) log p - log q
        p = logp.exp()
        kl = (p * diff).sum(-1)  # (...)
        ctx.save_for_backward(p, diff, kl)
        ctx.dtype = logits.dtype
        return kl

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        p, diff, kl = ctx.saved_tensors
        return (grad[..., None] * p * (diff - kl[..., None])).to(ctx.dtype), None


def kl_to_reference(logits: torch.Tensor, ref_logits: torch.Tensor, actions: torch.Tensor,
                    estimator: str = "exact") -> torch.Tensor:
    """Per-token KL(pi || pi_ref) (B, L).

    exact: sum over the vocabulary of p log(p / q); k1: log p(a) - log q(a); k3: (q/p)(a) - 1 - log(q/p)(a),
    where a are the sampled tokens (k1/k3 are unbiased estimators for large vocabularies).
    """
    if estimator == "exact":
        return ExactKL.apply(logits, ref_logits.detach())  # (B, L)
    logp = F.log_softmax(logits.float(), dim=-1)  # (B, L, V)
    logq = F.log_softmax(ref_logits.float(), dim=-1)  # (B, L, V)
    lp_a = logp.gather(-1, actions[..., None]).squeeze(-1)  # (B, L)
    lq_a = logq.gather(-1, actions[..., None]).squeeze(-1)  # (B, L)
    if estimator == "k1":
        return lp_a - lq_a
    if estimator == "k3":
        log_ratio = lq_a - lp_a
        return torch.exp(log_ratio) - 1.0 - log_ratio
    raise ValueError(f"unknown KL estimator {estimator!r}: use exact, k1 or k3")


def sequence_level(rewards: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The sequence-level ablation: every row's summed reward on its last valid token (B, L)."""
    total = (rewards * mask).sum(-1)  # (B,)
    last = (mask.long().cumsum(-1) == mask.sum(-1, keepdim=True)) & mask  # (B, L) one-hot on last valid
    return last * total[:, None]


def advantages(returns: torch.Tensor, values: torch.Tensor, mask: torch.Tensor, group: torch.Tensor | None,
               waypoint_ends: torch.Tensor | None, waypoint_ends_valid: torch.Tensor | None, *, baseline: str,
               advantage_norm: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(raw, normalised) advantages (B, L) from returns-to-go and detached values (B, L) (see rl_loss)."""
    if baseline in ("group", "group_value"):
        adv_raw = group_advantages(returns, mask, group, waypoint_ends, waypoint_ends_valid)  # (B, L)
        if baseline == "group_value":  # a plan alone in the batch's group (a closed-loop re-plan) takes V(s_t)
            alone = (group[:, None] == group[None, :]).sum(-1) == 1  # (B,)
            adv_raw = torch.where(alone[:, None], (returns - values) * mask.float(), adv_raw)
    elif baseline == "value":
        adv_raw = (returns - values) * mask.float()  # (B, L)
    else:
        raise ValueError(f"unknown baseline {baseline!r}: use value, group or group_value")
    if advantage_norm == "batch":
        adv = normalise(adv_raw, mask)  # (B, L)
    elif advantage_norm == "group":
        adv = group_normalise(adv_raw, mask, group)  # (B, L)
    elif advantage_norm == "none":
        adv = adv_raw
    else:
        raise ValueError(f"unknown advantage_norm {advantage_norm!r}: use batch, none or group")
    return adv_raw, adv


def advantage_scale(adv_raw: torch.Tensor, mask: torch.Tensor, advantage_norm: str, eps: float = 1e-8) -> torch.Tensor:
    """The divisor the policy gradient's advantages get (normalise's std over the batch; 1 without whitening),
    which the counterfactual term shares so both stay in one unit (group normalisation: the batch's std too)."""
    if advantage_norm == "none":
        return torch.ones((), device=adv_raw.device)
    return mean_std(adv_raw, mask, eps)[1]


def _per_position(x: torch.Tensor, where: torch.Tensor, length: int) -> torch.Tensor:
    """(B, M) each alternative's position's sum of x over that position's alternatives."""
    return torch.zeros(x.shape[0], length, device=x.device, dtype=x.dtype).scatter_add(1, where, x).gather(1, where)


def _position_max(x: torch.Tensor, where: torch.Tensor, valid: torch.Tensor, length: int) -> torch.Tensor:
    """(B, M) the max of x over each alternative's position's valid alternatives (-inf where there are none)."""
    x = torch.where(valid, x, torch.full_like(x, -torch.inf))
    top = torch.full((x.shape[0], length), -torch.inf, device=x.device, dtype=x.dtype)
    return top.scatter_reduce(1, where, x, reduce="amax").gather(1, where)


def counterfactual_rows(logp_all: torch.Tensor, positions: torch.Tensor, token_ids: torch.Tensor,
                        deltas: torch.Tensor, valid: torch.Tensor, eta: float = 0.0) -> torch.Tensor:
    """(B,) each row's surrogate over its alternatives' positions t, to be maximised. logp_all (B, L, V) log pi at
    the sampling temperature; positions, token_ids (B, M) int64, deltas (B, M) reward changes, valid (B, M) bool
    (magnified.rl.alternatives).

    eta = 0: sum_v pi(v | s_t) (dr_v - b_t), b_t the pi-weighted mean of dr over t's alternatives (detached): the
    expected policy gradient over those tokens' values, in closed form. It vanishes with pi(v), so a value the
    policy all but rules out gets almost no push however much less it costs.
    eta > 0: sum_v (q_v - pi~_v) log pi(v | s_t), with pi~ the policy renormalised over t's alternatives and
    q_v proportional to pi~_v exp(dr_v / eta) (both detached): the cross-entropy toward that re-weighted target
    (MPO's), minus the policy's own, so that equal dr give exactly zero; its value is 0 (a log-prob sum says
    nothing), its gradient that of the target."""
    b, l, v = logp_all.shape
    where = positions.clamp(0, l - 1)
    flat = (where * v + token_ids.clamp(0, v - 1))  # (B, M)
    logp = logp_all.reshape(b, l * v).gather(1, flat)  # (B, M)
    if eta > 0:
        with torch.no_grad():
            zero = torch.zeros_like(logp)
            w_own = torch.where(valid, (logp - _position_max(logp, where, valid, l)).exp(), zero)
            tilt = ((deltas - _position_max(deltas, where, valid, l)) / eta).exp()
            w = torch.where(valid, w_own * tilt, zero)  # equal dr: exactly w_own
            own = w_own / _per_position(w_own, where, l).clamp(min=1e-30)
            q = w / _per_position(w, where, l).clamp(min=1e-30)
        return ((q - own) * (logp - logp.detach()) * valid).sum(-1)  # its value 0, its gradient the target's
    p = logp.exp() * valid  # (B, M)
    with torch.no_grad():
        base = _per_position(p * deltas, where, l) / _per_position(p, where, l).clamp(min=1e-12)  # (B, M)
    return (p * (deltas - base) * valid).sum(-1)


def rl_loss(
    logits: torch.Tensor,
    ref_logits: torch.Tensor,
    values: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    mask: torch.Tensor,
    *,
    alpha: float,
    gamma: float = 1.0,
    value_coef: float = 0.5,
    kl_estimator: str = "exact",
    behaviour_logprobs: torch.Tensor | None = None,
    importance_clip: float = 0.0,
    temperature: float = 1.0,
    baseline: str = "value",
    advantage_norm: str = "batch",
    group: torch.Tensor | None = None,
    waypoint_ends: torch.Tensor | None = None,
    waypoint_ends_valid: torch.Tensor | None = None,
    rows: Rows | None = None,
    pg_mask: torch.Tensor | None = None,
    sampled: torch.Tensor | None = None,
    counterfactual: float = 0.0,
    alternatives: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    counterfactual_eta: float = 0.0,
) -> RLLoss:
    """The loss of docs/design.md.

    logits, ref_logits (B, L, V): policy and frozen reference at each output position
    values (B, L): V(s_t) from the value head; actions (B, L) int64: the sampled tokens
    rewards (B, L): per-token rewards (already placed, token- or sequence-level)
    mask (B, L) bool: True up to and including EOS (padding after EOS is masked out)
    behaviour_logprobs (B, L): the actor's sampling log-probs, for truncated importance weights
    temperature: rl.temperature; the log-probs, the KL and the importance weights are those of pi / T and
    pi_ref / T, the distributions the actors sample from
    baseline: value (A = Q - V) | group (leave-one-out per waypoint over each group, magnified.rl.advantages;
    needs group (B,), waypoint_ends (B, K), waypoint_ends_valid (B, K)) | group_value (group, and A = Q - V for
    a row alone in its group); advantage_norm: batch | none | group
    pg_mask (B, L) bool: the tokens the policy gradient acts on (default: all); the KL and value terms cover all
    sampled (B,) bool: rows whose plans were sampled (default: all). The others (median plans) take no part in the
    advantages, the policy gradient or the value loss: they train through the counterfactual term and the KL only
    counterfactual: weight of the closed-form expected policy gradient over the alternatives (positions, token
    ids, reward deltas, valid; each (B, M)), divided by the advantages' scale and added to the policy gradient;
    counterfactual_eta > 0: the target form of counterfactual_rows instead, in nats, not divided by the scale
    rows: the batch is this rank's equal share of a data-parallel batch: the advantages come from the whole
    batch (whitening and group baselines span it), and the terms' sums over this share, divided by its size
    and averaged over the ranks (as DDP averages gradients), are the whole batch's
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, not {temperature}")
    maskf = mask.float()
    batch = logits.shape[0]
    if temperature != 1.0:
        logits, ref_logits = logits / temperature, ref_logits / temperature  # (B, L, V)
    logp, logp_all = token_logprobs(logits, actions)  # (B, L), (B, L, V)

    returns = rewards_to_go(rewards.float(), mask, gamma)  # (B, L)
    pg_rows_mask = mask if sampled is None else mask & sampled[:, None]  # (B, L) the sampled plans' tokens
    if rows is None:
        adv_raw, adv = advantages(returns, values.detach().float(), pg_rows_mask, group, waypoint_ends,
                                  waypoint_ends_valid, baseline=baseline, advantage_norm=advantage_norm)  # (B, L)
        scale = advantage_scale(adv_raw, pg_rows_mask.float(), advantage_norm)
    else:  # whitening and group baselines span the whole batch: computed on it, then cut to this rank's rows
        whole = [rows.whole(x) for x in (returns, values.detach().float(), pg_rows_mask, group, waypoint_ends,
                                         waypoint_ends_valid)]
        whole_raw, whole_adv = advantages(*whole, baseline=baseline, advantage_norm=advantage_norm)
        scale = advantage_scale(whole_raw, whole[2].float(), advantage_norm)
        adv_raw, adv = rows.mine(whole_raw), rows.mine(whole_adv)

    weight = torch.ones_like(logp)
    if importance_clip > 0 and behaviour_logprobs is not None:
        weight = torch.exp(logp.detach() - behaviour_logprobs.float()).clamp(max=importance_clip)

    surrogate = weight * logp * adv * (pg_rows_mask if pg_mask is None else pg_rows_mask & pg_mask).float()  # (B, L)
    pg_rows = -surrogate.sum(-1) / batch  # (B,)
    if counterfactual > 0 and alternatives is not None:
        term = counterfactual_rows(logp_all, *alternatives, eta=counterfactual_eta)  # (B,)
        pg_rows = pg_rows - counterfactual * term / (1.0 if counterfactual_eta > 0 else scale) / batch
    pg = pg_rows.sum()
    kl_tok = kl_to_reference(logits, ref_logits, actions, kl_estimator) * maskf  # (B, L)
    kl = kl_tok.sum() / batch
    value = (((values.float() - returns) ** 2) * pg_rows_mask.float()).sum() / batch
    penalty = alpha * kl + value_coef * value
    total = (1.0 - alpha) * pg + penalty

    n = maskf.sum().clamp(min=1)
    keep = slice(None) if sampled is None else sampled  # the sampled rows
    with torch.no_grad():  # a diagnostic: no graph over (B, L, V)
        entropy = -(logp_all.exp() * logp_all).sum(-1)  # (B, L)
    return RLLoss(
        total=total, pg=pg.detach(), kl=kl.detach(), value=value.detach(),
        entropy=((entropy * maskf).sum() / n).detach(),
        kl_per_token=(kl_tok.sum() / n).detach(),
        mean_return=((returns[:, 0]).mean()).detach(),
        mean_advantage_raw=((adv_raw.sum() / n)).detach(),
        importance_weight_mean=((weight * maskf).sum() / n).detach(),
        informative_groups=0.0 if group is None else informative_fraction(returns[keep, 0], group[keep]),
        pg_rows=pg_rows, penalty=penalty,
    )
