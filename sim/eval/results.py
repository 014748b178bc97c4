"""One scene's evaluation result: the closed-loop record of an executed drive, and the summary over scenes."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from magnified.metrics.geometry import box_corners
from magnified.metrics.masked import Masked
from magnified.metrics.planning import (PlanCosts, ade_fde, aggregate, logged_future, metric_record, road_edge_index, route_progress, score_plans_against)
from magnified.metrics.kinematics import kinematic_infeasibility
from magnified.types.scene import Scene
from sim import simulator


@dataclass(frozen=True)
class SceneResult:
    """One scene's evaluation. H = horizon steps at sim_hz, step 1 = 0.1 s after the start.

    open_loop, closed_loop   metric records (magnified.metrics.planning.metric_record: METRIC_KEYS + `_valid`)
    open_loop_error          (H,) float [m] the t0 plan's L2 to the log; open_loop_error_valid (H,) bool
    log_divergence           (H,) float [m] the executed ego's L2 to the log; log_divergence_valid (H,) bool
    num_replans              policy calls made for this scene (the t0 plan included)
    overlap_by_step          (H,) int32 closed-loop c_t; offroad_by_step (H,) bool closed-loop I_t
    final_state              SimState at the end (kept for videos), or None
    plans                    ((step, (M, 2) world-frame plan at sim_hz), ...) executed from each step, or ()
    time_index               the scene's current time index in its log (with scenario_id, the scene's key)
    samples                  {"k": K, key: mean over K sampled plans} (sim.eval.samples), or None
    """

    index: int
    scenario_id: str
    open_loop: dict
    closed_loop: dict
    open_loop_error: np.ndarray
    open_loop_error_valid: np.ndarray
    log_divergence: np.ndarray
    log_divergence_valid: np.ndarray
    num_replans: int
    overlap_by_step: np.ndarray
    offroad_by_step: np.ndarray
    final_state: simulator.SimState | None = None
    plans: tuple = ()
    time_index: int | None = None
    samples: dict | None = None

    def to_json(self) -> dict:
        hits, off = np.flatnonzero(self.overlap_by_step), np.flatnonzero(self.offroad_by_step)
        return {"index": self.index, "scenario_id": self.scenario_id, "time_index": self.time_index,
                "num_replans": self.num_replans,
                "open_loop": self.open_loop, "closed_loop": self.closed_loop,
                "first_overlap_step": int(hits[0]) + 1 if len(hits) else None,
                "first_offroad_step": int(off[0]) + 1 if len(off) else None,
                "open_loop_error": _list(self.open_loop_error, self.open_loop_error_valid),
                "log_divergence": _list(self.log_divergence, self.log_divergence_valid),
                **({"samples": self.samples} if self.samples is not None else {})}


def _list(v: np.ndarray, ok: np.ndarray) -> list:
    return [round(float(x), 4) if o else None for x, o in zip(v, ok)]


@dataclass(frozen=True)
class ExecutedScore:
    """An executed drive scored: the metric record, the (H,) L2 to the logged ego [m] with its validity
    mask, and the per-step costs (one row)."""

    record: dict
    divergence: np.ndarray
    divergence_valid: np.ndarray
    costs: PlanCosts


def score_executed(log: Scene, ego_xy: np.ndarray, ego_heading: np.ndarray, agent_corners: np.ndarray,
                   agent_valid: np.ndarray, parse_failures: float, dt: float) -> ExecutedScore:
    """Closed-loop metric record of an executed ego path against the agents as they were simulated.

    log: the log Scene (world frame, its current time = the start); ego_xy (H, 2) and ego_heading (H,)
    at steps start+1..start+H; agent_corners (A, H, 4, 2) and agent_valid (A, H), the other agents
    at those steps.
    """
    t0, sdc = log.current_time_index, log.sdc_index
    h = len(ego_xy)
    xy, heading = np.asarray(ego_xy, np.float64)[None], np.asarray(ego_heading, np.float64)[None]  # (1, H, 2), (1, H)
    size = (float(log.tracks.length[sdc, t0]), float(log.tracks.width[sdc, t0]))
    costs = score_plans_against(xy, heading, size, agent_corners, agent_valid, road_edge_index(log.roadgraph))
    log_xy, log_ok = logged_future(log, h)
    origin = log.sdc_xy[t0]
    if log.route is not None:
        progress = route_progress(xy, log.route.xy, log.route.valid, log_xy[None], log_ok[None], None, origin)
    else:
        progress = Masked(np.zeros(1), np.zeros(1, bool))
    infeasible = kinematic_infeasibility(xy, dt, initial_speed=float(log.tracks.speed[sdc, t0]),
                                         initial_heading=float(log.tracks.heading[sdc, t0]), origin_xy=origin)
    rec = metric_record(ade_fde(xy, log_xy[None], log_ok[None], 1.0 / dt), costs, 0, progress, infeasible, False)
    rec["parse_failure_rate"] = float(parse_failures)  # the share of this scene's plans that failed to parse
    return ExecutedScore(rec, np.linalg.norm(xy[0] - log_xy, axis=-1), log_ok.copy(), costs)


def closed_loop_record(state: simulator.SimState, parse_failures: float, dt: float) -> ExecutedScore:
    """score_executed for a finished simulation."""
    ego_xy, ego_heading, corners, valid = executed_boxes(state)
    return score_executed(state.log, ego_xy, ego_heading, corners, valid, parse_failures, dt)


def executed_boxes(state: simulator.SimState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The simulated steps so far: ego xy (S, 2) and heading (S,), the other agents' corners (A-1, S, 4, 2)
    and validity (A-1, S), world frame."""
    xy, heading, valid = simulator.executed(state)  # (A, S, 2), (A, S), (A, S)
    sdc, s = state.sdc, xy.shape[1]
    others = np.flatnonzero(np.arange(xy.shape[0]) != sdc)
    sl = slice(state.start + 1, state.start + 1 + s)
    corners = box_corners(xy[others, :, 0], xy[others, :, 1], heading[others],
                          state.length[others, sl], state.width[others, sl])  # (A-1, S, 4, 2)
    return xy[sdc], heading[sdc], corners, valid[others]


def _mean_by_time(values: list[np.ndarray], valid: list[np.ndarray]) -> list:
    if not values:
        return []
    v, ok = np.stack(values), np.stack(valid)  # (n, H)
    cnt = ok.sum(0)
    mean = np.where(ok, v, 0.0).sum(0) / np.maximum(cnt, 1)
    return [round(float(m), 4) if c > 0 else None for m, c in zip(mean, cnt)]


@dataclass(frozen=True)
class Summary:
    """metrics.json's M (open_loop, closed_loop) and C (compounding) over a list of SceneResult."""

    open_loop: dict
    closed_loop: dict
    compounding: dict = field(default_factory=dict)


def summarize(results: list[SceneResult]) -> Summary:
    comp = {"log_divergence_by_time": _mean_by_time([r.log_divergence for r in results],
                                                    [r.log_divergence_valid for r in results]),
            "open_loop_error_by_time": _mean_by_time([r.open_loop_error for r in results],
                                                     [r.open_loop_error_valid for r in results])}
    return Summary(aggregate([r.open_loop for r in results]), aggregate([r.closed_loop for r in results]), comp)
