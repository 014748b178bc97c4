"""Open- and closed-loop evaluation of a planner on log scenes: re-plan every K steps, score, compounding error."""
from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field

import numpy as np

from magnified.config import Config
from magnified.metrics.geometry import box_corners
from magnified.metrics.planning import (Masked, PlanCosts, road_edge_index, ade_fde, aggregate, kinematic_infeasibility, logged_future, metric_record,
                               route_progress, scene_metrics, score_plans_against)
from magnified.types.scene import Scene
from magnified.inputs.codec import upsample
from sim import simulator
from sim.dynamics import get_dynamics
from sim.eval.baselines import plan_rate


@dataclass(frozen=True)
class EvalSettings:
    """What one evaluation runs: re-plan period K [steps], agent model, ego dynamics, horizon [steps]."""

    replan_every: int = 5
    agents: str = "log"
    dynamics: str = "waypoint"
    horizon_steps: int = simulator.HORIZON_STEPS
    sim_hz: float = simulator.SIM_HZ
    seed: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.replan_every <= self.horizon_steps:
            raise ValueError(f"replan_every must be in [1, {self.horizon_steps}], got {self.replan_every}")
        get_dynamics(self.dynamics)
        if self.agents not in ("log", "idm"):
            raise ValueError(f"agents must be log or idm, not {self.agents!r}")

    @staticmethod
    def from_config(cfg: Config) -> "EvalSettings":
        e = cfg.eval
        return EvalSettings(e.replan_every, e.agents, e.dynamics, simulator.HORIZON_STEPS, cfg.trajectory.sim_hz, e.seed)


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

    def to_json(self) -> dict:
        hits, off = np.flatnonzero(self.overlap_by_step), np.flatnonzero(self.offroad_by_step)
        return {"index": self.index, "scenario_id": self.scenario_id, "num_replans": self.num_replans,
                "open_loop": self.open_loop, "closed_loop": self.closed_loop,
                "first_overlap_step": int(hits[0]) + 1 if len(hits) else None,
                "first_offroad_step": int(off[0]) + 1 if len(off) else None,
                "open_loop_error": _list(self.open_loop_error, self.open_loop_error_valid),
                "log_divergence": _list(self.log_divergence, self.log_divergence_valid)}


@dataclass
class Timing:
    """Wall time [s] spent in the policy (planner.plan, rasters and prompts included) and in simulation
    (reset, dynamics, stepping, observing, scoring), and the steps simulated."""

    policy_s: float = 0.0
    sim_s: float = 0.0
    sim_steps: int = 0
    policy_calls: int = 0
    planned_scenes: int = 0

    def add(self, other: "Timing") -> None:
        for k in ("policy_s", "sim_s", "sim_steps", "policy_calls", "planned_scenes"):
            setattr(self, k, getattr(self, k) + getattr(other, k))


def _list(v: np.ndarray, ok: np.ndarray) -> list:
    return [round(float(x), 4) if o else None for x, o in zip(v, ok)]


def plan_to_world(planner, result, scene: Scene, settings: EvalSettings) -> tuple[np.ndarray, np.ndarray]:
    """A planner result -> (H, 2) world-frame plan at sim_hz from the scene's ego at its current time,
    and (H,) bool: the plan reaches that step. Past the plan's end it holds its last point."""
    xy = np.asarray(result.xy, np.float64).reshape(-1, 2)
    h = settings.horizon_steps
    if len(xy) == 0:
        xy10 = np.zeros((0, 2))
    else:
        hz = plan_rate(planner, result)
        xy10 = xy if abs(hz - settings.sim_hz) < 1e-9 else upsample(xy, hz, settings.sim_hz)  # (M, 2)
    m = min(len(xy10), h)
    out = np.zeros((h, 2))
    out[:m] = xy10[:m]
    if 0 < m < h:
        out[m:] = xy10[m - 1]
    return scene.ego_frame().to_world(out), np.arange(h) < m


def _call_planner(planner, scenes: list[Scene], seed: int, timing: Timing) -> list:
    """planner.plan, with a seeded torch generator when the planner takes one (sampling decoders)."""
    kwargs = {}
    if "generator" in inspect.signature(planner.plan).parameters:
        import torch

        kwargs["generator"] = torch.Generator().manual_seed(int(seed) % (2**63))
    t = time.perf_counter()
    out = planner.plan(scenes, **kwargs)
    timing.policy_s += time.perf_counter() - t
    timing.policy_calls += 1
    timing.planned_scenes += len(scenes)
    if len(out) != len(scenes):
        raise RuntimeError(f"planner returned {len(out)} plans for {len(scenes)} scenes")
    return out


def _policy_inputs(planner, states: list[simulator.SimState]) -> list[Scene]:
    """What the planner sees: the observation of the simulated past, or for privileged baselines
    (LogPlanner) the log at the current step."""
    if getattr(planner, "uses_log", False):
        return [s.log.with_current_time(s.timestep) for s in states]
    return [simulator.observe(s) for s in states]


def score_executed(log: Scene, ego_xy: np.ndarray, ego_heading: np.ndarray, agent_corners: np.ndarray,
                   agent_valid: np.ndarray, parse_failures: float, dt: float) -> tuple[dict, np.ndarray, np.ndarray, PlanCosts]:
    """Closed-loop metric record of an executed ego path against the agents as they were simulated.

    log: the log Scene (world frame, its current time = the start); ego_xy (H, 2) and ego_heading (H,)
    at steps start+1..start+H; agent_corners (A, H, 4, 2) and agent_valid (A, H), the other agents
    at those steps. Returns the record, the (H,) L2 to the logged ego with its validity mask, and the
    per-step costs (one row).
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
    return rec, np.linalg.norm(xy[0] - log_xy, axis=-1), log_ok.copy(), costs


def closed_loop_record(state: simulator.SimState, parse_failures: float, dt: float) -> tuple[dict, np.ndarray, np.ndarray, PlanCosts]:
    """score_executed for a finished simulation."""
    xy, heading, valid = simulator.executed(state)  # (A, H, 2), (A, H), (A, H)
    sdc, h = state.sdc, xy.shape[1]
    others = np.flatnonzero(np.arange(xy.shape[0]) != sdc)
    sl = slice(state.start + 1, state.start + 1 + h)
    corners = box_corners(xy[others, :, 0], xy[others, :, 1], heading[others],
                          state.length[others, sl], state.width[others, sl])  # (A-1, H, 4, 2)
    return score_executed(state.log, xy[sdc], heading[sdc], corners, valid[others], parse_failures, dt)


def evaluate_batch(scenes: list[Scene], planner, settings: EvalSettings, first_index: int = 0,
                   keep_traces: int = 0) -> tuple[list[SceneResult], Timing]:
    """Open and closed loop for a batch of scenes in lockstep, one batched planner call per re-plan.

    The t0 plan is scored open loop against the log and is also the closed loop's first plan, so
    K = horizon reproduces the open-loop numbers. Scenes with index < keep_traces keep their final
    state and plans (for videos).
    """
    timing = Timing()
    t_start = time.perf_counter()
    dynamics = get_dynamics(settings.dynamics)
    dt, h, k = 1.0 / settings.sim_hz, settings.horizon_steps, settings.replan_every
    states = [simulator.reset(s, settings.agents, h, dt) for s in scenes]
    seed = settings.seed * 1_000_003 + first_index
    inputs = _policy_inputs(planner, states)
    results = _call_planner(planner, inputs, seed, timing)
    plans = [plan_to_world(planner, r, sc, settings) for r, sc in zip(results, inputs)]
    failures = [0 if r.parse_ok else 1 for r in results]
    open_records, ol_err = [], []
    for st, (plan, ok), r in zip(states, plans, results):
        open_records.append(scene_metrics(st.log, plan, ok, parse_failed=not r.parse_ok, hz=settings.sim_hz))
        log_xy, log_ok = logged_future(st.log, h)
        ol_err.append((np.linalg.norm(plan - log_xy, axis=-1), log_ok & ok))
    traces: list[list] = [[(0, p)] if first_index + i < keep_traces else [] for i, (p, _) in enumerate(plans)]
    replans = 1
    for step_i in range(0, h, k):
        if step_i > 0:
            inputs = _policy_inputs(planner, states)
            results = _call_planner(planner, inputs, seed + 7919 * step_i, timing)
            plans = [plan_to_world(planner, r, sc, settings) for r, sc in zip(results, inputs)]
            failures = [f + (0 if r.parse_ok else 1) for f, r in zip(failures, results)]
            replans += 1
            for i, (p, _) in enumerate(plans):
                if first_index + i < keep_traces:
                    traces[i].append((step_i, p))
        n = min(k, h - step_i)
        poses = np.stack([s.ego_pose() for s in states])  # (B, 4)
        rollout = dynamics(np.stack([p[:n] for p, _ in plans]), poses, dt)  # (B, n, ...)
        for j in range(n):
            pose_j = rollout.pose(j)  # (B, 4)
            states = [simulator.step(s, pose_j[i]) for i, s in enumerate(states)]
        timing.sim_steps += n * len(states)
    out = []
    for i, st in enumerate(states):
        rec, div, div_ok, costs = closed_loop_record(st, failures[i] / replans, dt)
        keep = first_index + i < keep_traces
        out.append(SceneResult(first_index + i, st.log.scenario_id, open_records[i], rec, ol_err[i][0], ol_err[i][1],
                               div, div_ok, replans, costs.overlap[0], costs.offroad[0],
                               st if keep else None, tuple(traces[i]) if keep else ()))
    timing.sim_s = (time.perf_counter() - t_start) - timing.policy_s
    return out, timing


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
