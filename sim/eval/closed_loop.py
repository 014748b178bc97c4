"""THE re-plan loop: every K steps a planner plans from what it sees, and the world executes the plan.

The evaluator (log scenes through the stateless simulator), the live highway-env loop and the Gymnasium
env all drive the ego through this module, so a plan is placed, executed and scored the same way in each.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from magnified.config import Config, EvalConfig
from magnified.inputs.codec import upsample
from magnified.metrics.planning import PlanCosts, logged_future, scene_metrics
from magnified.policy.base import Planner, PlanResult
from magnified.types.scene import Scene
from sim import simulator
from sim.dynamics import get_dynamics
from sim.eval.results import SceneResult, closed_loop_record, executed_boxes

_EVAL = EvalConfig()  # the defaults live in the config dataclass, once


@dataclass(frozen=True)
class EvalSettings:
    """What one evaluation runs: re-plan period K [steps], agent model, ego dynamics, horizon [steps]."""

    replan_every: int = _EVAL.replan_every
    agents: str = _EVAL.agents
    dynamics: str = _EVAL.dynamics
    horizon_steps: int = simulator.HORIZON_STEPS
    sim_hz: float = simulator.SIM_HZ
    seed: int = _EVAL.seed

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


def plan_to_world(result: PlanResult, scene: Scene, settings: EvalSettings) -> tuple[np.ndarray, np.ndarray]:
    """A plan -> (H, 2) world-frame plan at sim_hz from the scene's ego at its current time,
    and (H,) bool: the plan reaches that step. Past the plan's end it holds its last point."""
    xy = np.asarray(result.xy, np.float64).reshape(-1, 2)
    h = settings.horizon_steps
    if len(xy) == 0:
        xy10 = np.zeros((0, 2))
    else:
        xy10 = xy if abs(result.hz - settings.sim_hz) < 1e-9 else upsample(xy, result.hz, settings.sim_hz)  # (M, 2)
    m = min(len(xy10), h)
    out = np.zeros((h, 2))
    out[:m] = xy10[:m]
    if 0 < m < h:
        out[m:] = xy10[m - 1]
    return scene.ego_frame().to_world(out), np.arange(h) < m


def call_planner(planner: Planner, scenes: list[Scene], seed: int, timing: Timing, samples: int = 1) -> list[PlanResult]:
    """planner.plan with a seeded torch generator (sampling planners use it), timed; `samples` = K > 1 (a
    ModelPlanner's) gives K plans per scene, plan j of scene i at i * K + j."""
    generator = torch.Generator().manual_seed(int(seed) % (2**63))
    t = time.perf_counter()
    out = planner.plan(scenes, generator=generator, **({"samples": samples} if samples > 1 else {}))
    timing.policy_s += time.perf_counter() - t
    timing.policy_calls += 1
    timing.planned_scenes += len(scenes) * samples
    if len(out) != len(scenes) * samples:
        raise RuntimeError(f"planner returned {len(out)} plans for {len(scenes)} scenes x {samples}")
    return out


class World(Protocol):
    """A batch of B drives the loop can observe and advance: log replay, live highway-env, ..."""

    def observe(self, privileged: bool, step: int) -> list[Scene]:
        """What the planner sees at `step` steps after the start, one Scene per drive: the observation
        of the simulated past, or (privileged) the log at that step."""

    def execute(self, plans_world: list[np.ndarray], num_steps: int) -> None:
        """Drive each ego `num_steps` steps along its (H, 2) world-frame plan at sim_hz."""

    def executed(self, i: int) -> tuple[np.ndarray, PlanCosts]:
        """Drive i so far: the ego's (S, 2) world-frame path and its per-step costs (1, S) against the other
        agents as they moved."""

    def agent_boxes(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Drive i's other agents as they moved, world frame: corners (A, S, 4, 2) and valid (A, S) at steps 1..S."""


class LogReplayWorld:
    """Log scenes in the stateless simulator: other agents by log replay or IDM, the ego by the dynamics."""

    def __init__(self, scenes: list[Scene], settings: EvalSettings):
        self.dt = 1.0 / settings.sim_hz
        self.dynamics = get_dynamics(settings.dynamics)
        self.states = [simulator.reset(s, settings.agents, settings.horizon_steps, self.dt) for s in scenes]

    def observe(self, privileged: bool, step: int) -> list[Scene]:
        if privileged:
            return [s.log.with_current_time(s.timestep) for s in self.states]
        return [simulator.observe(s) for s in self.states]

    def execute(self, plans_world: list[np.ndarray], num_steps: int) -> None:
        poses = np.stack([s.ego_pose() for s in self.states])  # (B, 4)
        rollout = self.dynamics(np.stack([p[:num_steps] for p in plans_world]), poses, self.dt)  # (B, n, ...)
        for j in range(num_steps):
            pose_j = rollout.pose(j)  # (B, 4)
            self.states = [simulator.step(s, pose_j[i]) for i, s in enumerate(self.states)]

    def executed(self, i: int) -> tuple[np.ndarray, PlanCosts]:
        return executed_boxes(self.states[i])[0], closed_loop_record(self.states[i], 0.0, self.dt).costs

    def agent_boxes(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return executed_boxes(self.states[i])[2:]

    def fork(self, rows: list[int]) -> LogReplayWorld:
        """A world whose drive j continues this world's drive rows[j] from its current state (the simulator's
        states are values, so forking copies nothing)."""
        world = object.__new__(LogReplayWorld)
        world.dt, world.dynamics, world.states = self.dt, self.dynamics, [self.states[i] for i in rows]
        return world


@dataclass
class ReplanTrace:
    """What the loop saw: the t0 scenes, plans and (H, 2) world plans with their (H,) reach masks; per drive
    the parse failures, the number of plans made, and (for drives < keep) every (step, world plan)."""

    first_scenes: list[Scene]
    first_results: list[PlanResult]
    first_plans: list[tuple[np.ndarray, np.ndarray]]
    failures: np.ndarray
    replans: int
    traces: list[list]


def replan_loop(world: World, planner: Planner, settings: EvalSettings, timing: Timing, seed: int,
                keep: int = 0, on_plan=None, start: int = 0) -> ReplanTrace | None:
    """Plan every K steps from what the world shows, execute K steps, until the horizon; one batched
    planner call per re-plan. The t0 plan is also the open-loop plan, so K = horizon is open loop.
    on_plan(step, scenes, results), if given, sees every re-plan's observations and plans. `start`: the
    world's drives are already `start` steps in (None when that is the horizon)."""
    h, k = settings.horizon_steps, settings.replan_every
    trace = None
    for step_i in range(start, h, k):
        scenes = world.observe(planner.uses_log, step_i)
        results = call_planner(planner, scenes, seed + 7919 * step_i, timing)
        if on_plan is not None:
            on_plan(step_i, scenes, results)
        plans = [plan_to_world(r, sc, settings) for r, sc in zip(results, scenes)]
        failed = np.array([0.0 if r.parse_ok else 1.0 for r in results])
        if trace is None:
            trace = ReplanTrace(scenes, results, plans, failed, 1, [[] for _ in scenes])
        else:
            trace.failures += failed
            trace.replans += 1
        for i, (p, _) in enumerate(plans[:keep]):
            trace.traces[i].append((step_i, p))
        n = min(k, h - step_i)
        world.execute([p for p, _ in plans], n)
        timing.sim_steps += n * len(scenes)
    return trace


def open_loop_records(logs: list[Scene], trace: ReplanTrace, settings: EvalSettings) -> list[tuple[dict, np.ndarray, np.ndarray]]:
    """Per drive: the t0 plan scored against the log, and its (H,) L2 to the logged ego with validity."""
    out = []
    for log, (plan, ok), r in zip(logs, trace.first_plans, trace.first_results):
        rec = scene_metrics(log, plan, ok, parse_failed=not r.parse_ok, hz=settings.sim_hz)
        log_xy, log_ok = logged_future(log, settings.horizon_steps)
        out.append((rec, np.linalg.norm(plan - log_xy, axis=-1), log_ok & ok))
    return out


def evaluate_batch(scenes: list[Scene], planner: Planner, settings: EvalSettings, first_index: int = 0,
                   keep_traces: int = 0) -> tuple[list[SceneResult], Timing]:
    """Open and closed loop for a batch of log scenes in lockstep. Scenes with index < keep_traces keep
    their final state and plans (for videos)."""
    timing = Timing()
    t_start = time.perf_counter()
    world = LogReplayWorld(scenes, settings)
    keep = max(0, min(len(scenes), keep_traces - first_index))
    trace = replan_loop(world, planner, settings, timing, settings.seed * 1_000_003 + first_index, keep)
    open_loop = open_loop_records([s.log for s in world.states], trace, settings)
    out = []
    for i, st in enumerate(world.states):
        score = closed_loop_record(st, trace.failures[i] / trace.replans, world.dt)
        kept = i < keep
        rec, err, err_ok = open_loop[i]
        out.append(SceneResult(first_index + i, st.log.scenario_id, rec, score.record, err, err_ok,
                               score.divergence, score.divergence_valid, trace.replans, score.costs.overlap[0],
                               score.costs.offroad[0], st if kept else None, tuple(trace.traces[i]) if kept else (),
                               time_index=st.log.current_time_index))
    timing.sim_s = (time.perf_counter() - t_start) - timing.policy_s
    return out, timing
