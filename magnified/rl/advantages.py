"""Advantage estimators: the learned value baseline (the paper's) and the group leave-one-out baseline.

The group estimator needs no critic. The K plans sampled for one scene form a group; for plan i and
waypoint w, every token of w gets its return-to-go minus the mean return-to-go from waypoint w of the
other K - 1 plans. It is unbiased (the baseline does not depend on plan i's own actions), keeps the
token-level credit of the rewards, and a group whose plans all return the same gets exactly zero.
"""
from __future__ import annotations

import torch

EPS = 1e-8


def waypoint_of_token(ends: torch.Tensor, ends_valid: torch.Tensor, length: int) -> torch.Tensor:
    """(B, L) int64: the waypoint each token belongs to. ends (B, K) int64, the token holding waypoint k's
    reward, valid (B, K) bool; waypoint k's tokens are (end[k-1], end[k]], and tokens after the last
    waypoint (EOS, a failed tail) belong to waypoint K_b, the plan's remainder."""
    t = torch.arange(length, device=ends.device)  # (L,)
    before = (ends[:, None, :] < t[None, :, None]) & ends_valid[:, None, :]  # (B, L, K) waypoint k ended before t
    return before.sum(-1)  # (B, L)


def returns_from_waypoints(returns: torch.Tensor, mask: torch.Tensor, ends: torch.Tensor,
                           ends_valid: torch.Tensor) -> torch.Tensor:
    """(B, K + 1): each plan's return-to-go from the first token of waypoint w (w = 0..K; w = K_b is its
    remainder after the last waypoint, 0 when nothing follows), and past K_b its remainder again, so a plan
    that wrote fewer waypoints compares by what it has left."""
    b, l = returns.shape
    k = ends.shape[1]
    starts = torch.cat([torch.zeros(b, 1, dtype=torch.long, device=ends.device), ends + 1], 1)  # (B, K + 1)
    counts = ends_valid.sum(-1)  # (B,) K_b
    w = torch.arange(k + 1, device=ends.device)[None, :].expand(b, -1)  # (B, K + 1)
    starts = starts.gather(1, torch.minimum(w, counts[:, None]))  # (B, K + 1) clamped to the remainder
    inside = starts < mask.sum(-1, keepdim=True)  # (B, K + 1) the start is a real token
    values = returns.gather(1, starts.clamp(max=l - 1))  # (B, K + 1)
    return torch.where(inside, values, torch.zeros_like(values))


def group_advantages(returns: torch.Tensor, mask: torch.Tensor, group: torch.Tensor, ends: torch.Tensor,
                     ends_valid: torch.Tensor) -> torch.Tensor:
    """Token-level leave-one-out advantages (B, L).

    returns (B, L) float rewards-to-go; mask (B, L) bool valid tokens; group (B,) int64, rows of one
    scene share it; ends (B, K) int64 and ends_valid (B, K) bool, each row's waypoint reward tokens.
    A row alone in its group gets 0 (no baseline without another plan of its scene).
    """
    b, l = returns.shape
    per_waypoint = returns_from_waypoints(returns, mask, ends, ends_valid)  # (B, K + 1)
    w = waypoint_of_token(ends, ends_valid, l)  # (B, L)
    others = (group[:, None] == group[None, :]) & ~torch.eye(b, dtype=torch.bool, device=group.device)  # (B, B)
    counts = ends_valid.sum(-1)  # (B,)
    # other plan j's return from the waypoint token t of row i sits in: (B_i, B_j, L)
    idx = torch.minimum(w[:, None, :], counts[None, :, None])  # (B, B, L)
    theirs = per_waypoint[None, :, :].expand(b, -1, -1).gather(2, idx)  # (B, B, L)
    n = others.sum(-1)  # (B,) other plans of the scene in the batch
    baseline = (theirs * others[:, :, None]).sum(1) / n.clamp(min=1)[:, None]  # (B, L)
    adv = (returns - baseline) * mask
    return torch.where((n > 0)[:, None], adv, torch.zeros_like(adv))


def group_normalise(adv: torch.Tensor, mask: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """Each group's advantages divided by their std over the group's valid tokens (zero stays zero)."""
    maskf = mask.float()
    same = (group[:, None] == group[None, :]).float()  # (B, B)
    n = (same @ maskf.sum(-1, keepdim=True)).clamp(min=1)  # (B, 1) valid tokens of the row's group
    mean = (same @ (adv * maskf).sum(-1, keepdim=True)) / n  # (B, 1)
    sq = (same @ (((adv - mean) * maskf) ** 2).sum(-1, keepdim=True)) / n  # (B, 1)
    return adv / torch.sqrt(sq + EPS) * maskf


def informative_fraction(returns: torch.Tensor, group: torch.Tensor) -> float:
    """The share of groups with at least two plans whose whole-plan returns (B,) differ: only those carry a
    group baseline's signal."""
    groups = [returns[group == g] for g in torch.unique(group)]
    sized = [r for r in groups if len(r) > 1]
    return sum(bool((r.max() - r.min()).abs() > EPS) for r in sized) / max(1, len(sized))
