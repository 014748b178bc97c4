"""Closed loop on live highway-env episodes through sim.scenes.highway.adapter.HighwayAdapter (reactive highway-env traffic).

Each episode seed is first recorded with highway-env's own IDM/MOBIL ego (sim.scenes.highway.recording.record_episode):
that recording is the log for open-loop scoring and for ADE / log divergence. The same seed is then
replayed live: the adapter reaches the log's current time (index 10) in the same state, and the
planner drives the ego from there while highway-env's IDM traffic reacts to it. Episodes whose
expert crashes or leaves the road are skipped, as in record_scenes.
"""
from __future__ import annotations

import time

import numpy as np

from magnified.metrics.geometry import box_corners
from magnified.metrics.planning import PlanCosts, logged_future
from magnified.policy.base import Planner
from magnified.types.frame import Frame
from magnified.types.scene import Scene
from sim.eval.closed_loop import EvalSettings, Timing, open_loop_records, replan_loop
from sim.eval.results import SceneResult, score_executed
from sim.scenes.highway.adapter import CURRENT_INDEX, HighwayAdapter, make_env
from sim.scenes.highway.recording import record_episode


def _others_now(adapter: HighwayAdapter) -> tuple[np.ndarray, np.ndarray]:
    """Every other road object now: boxes (K, 4, 2) and track ids (K,), Scene frame."""
    scene = adapter.scene()
    tr, t = scene.tracks, CURRENT_INDEX
    rows = np.flatnonzero(tr.valid[:, t] & (np.arange(tr.num_objects) != scene.sdc_index))
    return box_corners(tr.x[rows, t], tr.y[rows, t], tr.heading[rows, t], tr.length[rows, t], tr.width[rows, t]), tr.ids[rows]


class HighwayWorld:
    """Live highway-env episodes, one adapter each, with their recordings as the logs; records what it drove."""

    def __init__(self, env_id: str, seeds: list[int], logs: list[Scene], settings: EvalSettings,
                 config_overrides: dict | None = None):
        self.logs, self.settings = logs, settings
        self.adapters = [HighwayAdapter(env_id, s, config_overrides) for s in seeds]
        h = settings.horizon_steps
        self.ego_xy, self.ego_heading = np.zeros((len(logs), h, 2)), np.zeros((len(logs), h))
        self.boxes: list[list[dict]] = [[] for _ in logs]  # per episode, per step: {track id: (4, 2) corners}
        self.crashed = np.zeros(len(logs), bool)
        self.step = 0

    def observe(self, privileged: bool, step: int) -> list[Scene]:
        if privileged:  # the expert replays its recording
            return [log.with_current_time(CURRENT_INDEX + step) for log in self.logs]
        return [a.scene() for a in self.adapters]

    def execute(self, plans_world: list[np.ndarray], num_steps: int) -> None:
        for j in range(num_steps):
            for e, (a, plan) in enumerate(zip(self.adapters, plans_world)):
                pose = a.ego_pose()
                local = Frame((pose[0], pose[1]), pose[2]).to_local(plan[j:])  # the rest of the plan, now
                a.step_plan(local, self.settings.sim_hz, num_steps=1, dynamics=self.settings.dynamics)
                self.ego_xy[e, self.step], self.ego_heading[e, self.step] = a.ego_pose()[:2], a.ego_pose()[2]
                self.crashed[e] |= a.crashed
                corners, ids = _others_now(a)
                self.boxes[e].append({int(i): c for i, c in zip(ids, corners)})
            self.step += 1

    def agent_boxes(self, e: int) -> tuple[np.ndarray, np.ndarray]:
        """Episode e's other road objects over the drive: corners (K, H, 4, 2) and valid (K, H)."""
        ids = sorted({i for step in self.boxes[e] for i in step})
        h = self.settings.horizon_steps
        corners, valid = np.zeros((len(ids), h, 4, 2)), np.zeros((len(ids), h), bool)
        for j, step in enumerate(self.boxes[e]):
            for r, i in enumerate(ids):
                if i in step:
                    corners[r, j], valid[r, j] = step[i], True
        return corners, valid

    def executed(self, e: int) -> tuple[np.ndarray, PlanCosts]:
        corners, valid = self.agent_boxes(e)
        s = self.step
        score = score_executed(self.logs[e], self.ego_xy[e, :s], self.ego_heading[e, :s], corners[:, :s],
                               valid[:, :s], 0.0, 1.0 / self.settings.sim_hz)
        return self.ego_xy[e, :s], score.costs

    def close(self) -> None:
        for a in self.adapters:
            a.close()


def record_clean_episodes(env_id: str, num_episodes: int, seed: int, config_overrides: dict | None = None,
                          max_attempts: int | None = None) -> tuple[list[int], list[Scene]]:
    """(env seeds, recorded logs) of `num_episodes` episodes whose highway-env expert neither crashes nor
    leaves the road, trying seeds seed * 1_000_003 + 0, 1, ..."""
    env = make_env(env_id, config_overrides)
    logs, seeds, attempt = [], [], 0
    limit = max_attempts if max_attempts is not None else 10 * num_episodes + 10
    try:
        while len(logs) < num_episodes and attempt < limit:
            s = seed * 1_000_003 + attempt
            attempt += 1
            log = record_episode(env, env_id, s, scenario_id=f"{env_id}-live-seed{s}")
            if log is not None:
                logs.append(log)
                seeds.append(s)
    finally:
        env.close()
    return seeds, logs


def evaluate_highway(env_id: str, num_episodes: int, planner: Planner, settings: EvalSettings,
                     config_overrides: dict | None = None, max_attempts: int | None = None) -> tuple[list[SceneResult], Timing]:
    """Open and closed loop on `num_episodes` clean live episodes of env_id, planned in one batch per re-plan."""
    timing = Timing()
    start = time.perf_counter()
    seeds, logs = record_clean_episodes(env_id, num_episodes, settings.seed, config_overrides, max_attempts)
    world = HighwayWorld(env_id, seeds, logs, settings, config_overrides)
    try:
        trace = replan_loop(world, planner, settings, timing, settings.seed * 1_000_003)
    finally:
        world.close()
    # The recording is the log; every step of the t0 plan is scored against it, as before the shared loop.
    trace.first_plans = [(p, np.ones_like(ok)) for p, ok in trace.first_plans]
    open_loop = open_loop_records(logs, trace, settings)
    dt, out = 1.0 / settings.sim_hz, []
    for e, log in enumerate(logs):
        corners, valid = world.agent_boxes(e)
        score = score_executed(log, world.ego_xy[e], world.ego_heading[e], corners, valid,
                               trace.failures[e] / trace.replans, dt)
        score.record["highway_crashed"] = bool(world.crashed[e])  # highway-env's own collision flag, for comparison
        rec, err, _ = open_loop[e]
        _, log_ok = logged_future(log, settings.horizon_steps)
        out.append(SceneResult(e, log.scenario_id, rec, score.record, err, log_ok, score.divergence,
                               score.divergence_valid, trace.replans, score.costs.overlap[0], score.costs.offroad[0],
                               time_index=log.current_time_index))
    timing.sim_s = time.perf_counter() - start - timing.policy_s
    return out, timing
