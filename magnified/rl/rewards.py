"""Rewards: named, weighted per-waypoint cost terms and their placement on output tokens."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from magnified.config import RewardConfig
from magnified.metrics.planning import PlanCosts, route_arc_length
from magnified.metrics.kinematics import kinematic_flags
from magnified.errors import MagnifiedError


class RewardError(MagnifiedError, ValueError):
    """A reward was built or called with unknown terms or missing inputs."""


@dataclass(frozen=True)
class WaypointCosts:
    """Costs of one plan at its N written waypoints (each the max/sum over its 10 Hz window).

    overlap     (N,) int32, c_t: other agents overlapped
    offroad     (N,) bool, I_t: ego off-road
    valid       (N,) bool, the waypoint exists (was parsed); rewards are 0 elsewhere
    jerk        (N,) float [m/s^3], |jerk| of the waypoint sequence at its own rate, or None
    progress    (N,) float [m], route arc length gained over the window, or None
    infeasible  (N,) bool, any kinematically infeasible step in the window, or None
    edge_clearance, agent_clearance (N,) float [m], the least clearance to a road edge / another agent's box over
                the window (PlanCosts; negative: off-road / overlapping, +inf: nothing to clear), or None
    log_error   (N,) float [m], the waypoint's distance from the logged ego position at its step (NaN where the log
                is invalid), or None
    """

    overlap: np.ndarray
    offroad: np.ndarray
    valid: np.ndarray
    jerk: np.ndarray | None = None
    progress: np.ndarray | None = None
    infeasible: np.ndarray | None = None
    edge_clearance: np.ndarray | None = None
    agent_clearance: np.ndarray | None = None
    log_error: np.ndarray | None = None

    @property
    def num_waypoints(self) -> int:
        return int(self.overlap.shape[0])


@dataclass(frozen=True)
class RewardTerms:
    """Per-waypoint rewards: total (N,) float32 and each active term's weighted share (N,) float32."""

    total: np.ndarray
    terms: dict[str, np.ndarray]


def _need(costs: WaypointCosts, name: str) -> np.ndarray:
    v = getattr(costs, name)
    if v is None:
        raise RewardError(f"reward term needs WaypointCosts.{name}, which is None")
    return np.asarray(v, np.float64)


def _unit(x: np.ndarray) -> np.ndarray:
    """A cost ramp clipped to [0, 1], 0 where it is unknown (NaN)."""
    return np.clip(np.nan_to_num(x, nan=0.0), 0.0, 1.0)


def nearness(clearance: np.ndarray, margin_m: float) -> np.ndarray:
    """The near-miss cost of a clearance [m]: 1 - clearance / margin, clipped to [0, 1] (1 at contact and past it,
    0 from the margin on); 0 where the clearance is unknown (NaN)."""
    with np.errstate(invalid="ignore"):
        return _unit(1.0 - np.asarray(clearance, np.float64) / margin_m)


def depth(clearance: np.ndarray, scale_m: float) -> np.ndarray:
    """The off-road depth cost of a clearance [m]: how far past the edge (-clearance) over scale, clipped to [0, 1]
    (0 on the road); 0 where the clearance is unknown (NaN)."""
    with np.errstate(invalid="ignore"):
        return _unit(-np.asarray(clearance, np.float64) / scale_m)


def imitation_cost(log_error: np.ndarray, scale_m: float) -> np.ndarray:
    """The imitation cost of a distance from the log [m]: distance / scale, clipped to [0, 1]; 0 where there is no
    log (NaN)."""
    return _unit(np.asarray(log_error, np.float64) / scale_m)


# Each term maps costs (and the reward's config) to a per-waypoint COST (N,); the reward adds -weight * cost.
TERMS: dict[str, Callable[[WaypointCosts, RewardConfig], np.ndarray]] = {}


def register_term(name: str, fn: Callable[[WaypointCosts, RewardConfig], np.ndarray]) -> None:
    if name in TERMS:
        raise RewardError(f"reward term {name!r} is already registered")
    TERMS[name] = fn


register_term("overlap", lambda c, cfg: np.asarray(c.overlap, np.float64))
register_term("offroad", lambda c, cfg: np.asarray(c.offroad, np.float64))
register_term("comfort", lambda c, cfg: np.abs(_need(c, "jerk")))
register_term("progress", lambda c, cfg: -_need(c, "progress"))  # progress is a reward: negative cost
register_term("infeasibility", lambda c, cfg: _need(c, "infeasible"))
register_term("near_edge", lambda c, cfg: nearness(_need(c, "edge_clearance"), cfg.near_m))
register_term("near_agent", lambda c, cfg: nearness(_need(c, "agent_clearance"), cfg.near_m))
register_term("offroad_depth", lambda c, cfg: depth(_need(c, "edge_clearance"), cfg.offroad_depth_m))
register_term("imitation", lambda c, cfg: imitation_cost(_need(c, "log_error"), cfg.imitation_m))
PATH_TERMS = ("comfort", "progress", "infeasibility")  # the terms that need the plan's 10 Hz path


def default_weights(cfg: RewardConfig) -> dict[str, float]:
    """Term weights from the config: r_t = -safety ((1-w_o) c_t + w_o I_t), plus the optional terms."""
    return {"overlap": cfg.safety * (1.0 - cfg.w_o), "offroad": cfg.safety * cfg.w_o, "comfort": cfg.comfort,
            "progress": cfg.progress, "infeasibility": cfg.infeasibility, "near_edge": cfg.near_edge,
            "near_agent": cfg.near_agent, "offroad_depth": cfg.offroad_depth, "imitation": cfg.imitation}


class Reward:
    """A weighted sum of named terms. Terms with weight 0 are off; an unknown name is an error."""

    def __init__(self, cfg: RewardConfig | None = None, weights: Mapping[str, float] | None = None) -> None:
        self.cfg = RewardConfig() if cfg is None else cfg
        w = default_weights(self.cfg) if weights is None else dict(weights)
        unknown = sorted(set(w) - set(TERMS))
        if unknown:
            raise RewardError(f"unknown reward term(s) {unknown}; known: {sorted(TERMS)}")
        # reward.scale multiplies every weight and the parse-failure penalty: 0 leaves no reward at all.
        self.weights = {name: float(v) * self.cfg.scale for name, v in w.items() if v * self.cfg.scale != 0.0}
        self.parse_failure_penalty = float(self.cfg.parse_failure_penalty) * self.cfg.scale

    def uses(self, *names: str) -> bool:
        """Whether any of the named terms is on (its costs are worth computing)."""
        return any(name in self.weights for name in names)

    def step_rewards(self, costs: PlanCosts) -> np.ndarray:
        """The reward of the box alone at each step of `costs` (K, T): the overlap, off-road and near-miss terms, the
        ones a single waypoint's position sets (what the counterfactual alternatives are priced by)."""
        w = self.weights.get
        return -(w("overlap", 0.0) * costs.overlap + w("offroad", 0.0) * (costs.offroad & costs.offroad_valid)
                 + w("near_edge", 0.0) * nearness(costs.edge_clearance, self.cfg.near_m)
                 + w("near_agent", 0.0) * nearness(costs.agent_clearance, self.cfg.near_m)
                 + w("offroad_depth", 0.0) * depth(costs.edge_clearance, self.cfg.offroad_depth_m))

    def imitation_rewards(self, xy: np.ndarray, log_xy: np.ndarray, log_valid: np.ndarray) -> np.ndarray:
        """The imitation term of positions xy (..., K, 2) against the log's (K, 2) at the same steps, valid (K,):
        (..., K), 0 where the term is off or the log invalid (how the counterfactual alternatives price it)."""
        return -self.weights.get("imitation", 0.0) * imitation_cost(plan_log_error(xy, log_xy, log_valid),
                                                                    self.cfg.imitation_m)

    def waypoint_rewards(self, costs: WaypointCosts) -> RewardTerms:
        """Reward per waypoint (N,), 0 at invalid waypoints, with each term's share for logging."""
        valid = np.asarray(costs.valid, bool)
        terms = {name: np.where(valid, -w * TERMS[name](costs, self.cfg), 0.0).astype(np.float32)
                 for name, w in self.weights.items()}
        total = np.sum(list(terms.values()), axis=0) if terms else np.zeros(valid.shape)
        return RewardTerms(total=np.asarray(total, np.float32), terms=terms)

    def token_rewards(self, waypoint_rewards: np.ndarray, waypoint_token: np.ndarray, num_tokens: int,
                      failure_token: int | None, missing_waypoints: int = 0) -> np.ndarray:
        """token_rewards with this reward's level and parse-failure penalty, charged once per waypoint the
        plan failed to write (at least once), so stopping early never costs less than the waypoints it skips."""
        penalty = self.parse_failure_penalty * max(1, int(missing_waypoints))
        return token_rewards(waypoint_rewards, waypoint_token, num_tokens, failure_token, penalty, self.cfg.level)


# ----------------------------------------------------------------------------- 10 Hz -> waypoints


def per_waypoint(c_10hz: np.ndarray, steps_per_waypoint: int) -> np.ndarray:
    """Max of a (T,) 10 Hz series over each waypoint's window of steps (k*s, (k+1)*s]: (T // s,).

    Waypoint k (0-based) sits at 10 Hz step (k+1)*s, so its window is array indices
    k*s .. (k+1)*s - 1 and no overlap between two waypoints is missed.
    """
    c = np.asarray(c_10hz)
    s = int(steps_per_waypoint)
    if s < 1 or c.shape[-1] % s:
        raise ValueError(f"per_waypoint: {c.shape[-1]} steps do not split into windows of {s}")
    return c.reshape(c.shape[:-1] + (c.shape[-1] // s, s)).max(axis=-1)


def waypoint_costs(costs: PlanCosts, row: int, steps_per_waypoint: int, plan_10hz: np.ndarray | None = None,
                   dt: float = 0.1, route_xy: np.ndarray | None = None, route_valid: np.ndarray | None = None,
                   initial_speed: float | None = None, initial_heading: float = 0.0,
                   origin_xy=(0.0, 0.0), log_error_10hz: np.ndarray | None = None) -> WaypointCosts:
    """WaypointCosts of plan `row` of `costs` (10 Hz); jerk, infeasibility and (with a route)
    progress are filled in when its 10 Hz plan (T, 2) [m] is given, log_error when the plan's distance from the log at
    each step (T,) [m] is (plan_log_error). Jerk and infeasibility are
    judged at the waypoints' own rate (every `steps_per_waypoint` steps), so the kinks of a
    linearly upsampled plan do not count as spikes."""
    s = steps_per_waypoint
    valid = ~per_waypoint(~costs.valid[row], s)  # a waypoint is scored only when its whole window is valid
    jerk = progress = infeasible = None
    if plan_10hz is not None:
        plan = np.asarray(plan_10hz, np.float64)  # (T, 2)
        h = dt * s  # [s] between waypoints
        p = np.concatenate([np.asarray(origin_xy, np.float64)[None], plan[s - 1::s]])  # (N+1, 2) waypoints
        vel = np.diff(p, axis=0) / h  # (N, 2) [m/s]
        v0 = vel[:1] if initial_speed is None else np.array([[initial_speed * np.cos(initial_heading),
                                                             initial_speed * np.sin(initial_heading)]])
        acc = np.diff(np.concatenate([v0, vel]), axis=0) / h  # (N, 2) [m/s^2]
        jerk = np.linalg.norm(np.diff(np.concatenate([acc[:1], acc]), axis=0) / h, axis=-1)  # (N,) [m/s^3]
        flags, _ = kinematic_flags(plan[None], dt, None if initial_speed is None else [initial_speed],
                                   initial_heading, np.asarray(origin_xy, np.float64)[None],
                                   costs.valid[row][None], window_steps=s)
        infeasible = per_waypoint(flags[0], s)
        if route_xy is not None:
            rv = np.ones(len(route_xy), bool) if route_valid is None else route_valid
            arc, ok = route_arc_length(p, route_xy, rv)  # (N+1,)
            progress = np.diff(arc) if ok.all() else np.zeros(len(arc) - 1)
    return WaypointCosts(overlap=per_waypoint(costs.overlap[row], s).astype(np.int32),
                         offroad=per_waypoint(costs.offroad[row] & costs.offroad_valid[row], s), valid=valid,
                         jerk=jerk, progress=progress, infeasible=infeasible,
                         edge_clearance=-per_waypoint(-costs.edge_clearance[row], s),
                         agent_clearance=-per_waypoint(-costs.agent_clearance[row], s),
                         log_error=None if log_error_10hz is None else np.asarray(log_error_10hz, np.float64)[s - 1::s])


def plan_log_error(plan_10hz: np.ndarray, log_xy: np.ndarray, log_valid: np.ndarray,
                   plan_valid: np.ndarray | None = None) -> np.ndarray:
    """Distance [m] (..., T) of a 10 Hz path (..., T, 2) from the logged ego positions (T, 2) at the same steps; NaN
    where the log (or the path, given plan_valid) is invalid."""
    ok = np.asarray(log_valid, bool) & (True if plan_valid is None else np.asarray(plan_valid, bool))
    d = np.linalg.norm(np.asarray(plan_10hz, np.float64) - np.asarray(log_xy, np.float64), axis=-1)
    return np.where(ok, d, np.nan)


# ----------------------------------------------------------------------------- tokens


def token_rewards(waypoint_rewards: np.ndarray, waypoint_token: np.ndarray, num_tokens: int,
                  failure_token: int | None, parse_failure_penalty: float, level: str = "token") -> np.ndarray:
    """Per-token rewards (L,) float32 for an output of `num_tokens` tokens.

    Waypoint k's reward goes on token waypoint_token[k] (the codec's alignment: the token just
    before the ` and ` that ends it, or its own last token for the final waypoint); the parse
    failure, if any, puts -parse_failure_penalty on `failure_token`; every other token gets 0.
    level "sequence" puts the sum of all of it on the last token instead.
    """
    r = np.asarray(waypoint_rewards, np.float64).reshape(-1)
    idx = np.asarray(waypoint_token, np.int64).reshape(-1)
    if r.shape != idx.shape:
        raise ValueError(f"token_rewards: {r.shape[0]} waypoint rewards but {idx.shape[0]} token indices")
    if level not in ("token", "sequence"):
        raise ValueError(f"token_rewards: level must be token or sequence, not {level!r}")
    out = np.zeros(int(num_tokens), np.float64)
    bad = idx[(idx < 0) | (idx >= num_tokens)]
    if len(bad):
        raise ValueError(f"token_rewards: token index {int(bad[0])} outside an output of {num_tokens} tokens")
    np.add.at(out, idx, r)
    if failure_token is not None:
        if not 0 <= failure_token < num_tokens:
            raise ValueError(f"token_rewards: failure token {failure_token} outside an output of {num_tokens} tokens")
        out[failure_token] -= parse_failure_penalty
    if level == "sequence":
        total = out.sum()
        out[:] = 0.0
        if num_tokens:
            out[-1] = total
    return out.astype(np.float32)
