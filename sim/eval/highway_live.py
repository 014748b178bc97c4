"""Closed loop on live highway-env episodes through sim.scenes.highway.adapter.HighwayAdapter (reactive highway-env traffic).

Each episode seed is first recorded with highway-env's own IDM/MOBIL ego (sim.scenes.highway.adapter.record_episode):
that recording is the log for open-loop scoring and for ADE / log divergence. The same seed is then
replayed live: the adapter reaches the log's current time (index 10) in the same state, and the
planner drives the ego from there while highway-env's IDM traffic reacts to it. Episodes whose
expert crashes or leaves the road are skipped, as in record_scenes.
"""
from __future__ import annotations

import time

import numpy as np

from magnified.metrics.geometry import box_corners
from magnified.metrics.planning import logged_future, scene_metrics
from magnified.types.scene import Frame
from sim.eval.closed_loop import EvalSettings, SceneResult, Timing, _call_planner, plan_to_world, score_executed
from sim.scenes.highway.adapter import CURRENT_INDEX, HighwayAdapter, make_env, record_episode


def _others_now(adapter: HighwayAdapter) -> tuple[np.ndarray, np.ndarray]:
    """Every other road object now: boxes (K, 4, 2) and track ids (K,), Scene frame."""
    scene = adapter.scene()
    tr, t = scene.tracks, CURRENT_INDEX
    rows = np.flatnonzero(tr.valid[:, t] & (np.arange(tr.num_objects) != scene.sdc_index))
    return box_corners(tr.x[rows, t], tr.y[rows, t], tr.heading[rows, t], tr.length[rows, t], tr.width[rows, t]), tr.ids[rows]


def evaluate_highway(env_id: str, num_episodes: int, planner, settings: EvalSettings,
                     config_overrides: dict | None = None, max_attempts: int | None = None) -> tuple[list[SceneResult], Timing]:
    """Open and closed loop on `num_episodes` clean live episodes of env_id, planned in one batch per re-plan."""
    timing = Timing()
    start = time.perf_counter()
    env = make_env(env_id, config_overrides)
    logs, seeds, attempt = [], [], 0
    limit = max_attempts if max_attempts is not None else 10 * num_episodes + 10
    while len(logs) < num_episodes and attempt < limit:
        seed = settings.seed * 1_000_003 + attempt
        attempt += 1
        log = record_episode(env, env_id, seed, scenario_id=f"{env_id}-live-seed{seed}")
        if log is not None:
            logs.append(log)
            seeds.append(seed)
    env.close()
    adapters = [HighwayAdapter(env_id, s, config_overrides) for s in seeds]
    h, k, dt = settings.horizon_steps, settings.replan_every, 1.0 / settings.sim_hz
    ego_xy, ego_heading = np.zeros((len(logs), h, 2)), np.zeros((len(logs), h))
    boxes: list[list[dict]] = [[] for _ in logs]  # per episode, per step: {track id: (4, 2) corners}
    crashed = np.zeros(len(logs), bool)
    failures = np.zeros(len(logs))
    open_records, ol_err = [], []
    replans = 0
    for step_i in range(0, h, k):
        if getattr(planner, "uses_log", False):  # the expert replays its recording
            scenes = [log.with_current_time(CURRENT_INDEX + step_i) for log in logs]
        else:
            scenes = [a.scene() for a in adapters]
        results = _call_planner(planner, scenes, settings.seed * 1_000_003 + 7919 * step_i, timing)
        plans = [plan_to_world(planner, r, sc, settings)[0] for r, sc in zip(results, scenes)]
        failures += [0 if r.parse_ok else 1 for r in results]
        replans += 1
        if step_i == 0:
            for log, plan, r in zip(logs, plans, results):
                ok = np.ones(h, bool)
                open_records.append(scene_metrics(log, plan, ok, parse_failed=not r.parse_ok, hz=settings.sim_hz))
                log_xy, log_ok = logged_future(log, h)
                ol_err.append((np.linalg.norm(plan - log_xy, axis=-1), log_ok))
        for j in range(step_i, min(step_i + k, h)):
            for e, (a, plan) in enumerate(zip(adapters, plans)):
                pose = a.ego_pose()
                local = Frame((pose[0], pose[1]), pose[2]).to_local(plan[j - step_i:])  # the rest of the plan, now
                a.step_plan(local, settings.sim_hz, num_steps=1, dynamics=settings.dynamics)
                ego_xy[e, j], ego_heading[e, j] = a.ego_pose()[:2], a.ego_pose()[2]
                crashed[e] |= a.crashed
                corners, ids = _others_now(a)
                boxes[e].append({int(i): c for i, c in zip(ids, corners)})
            timing.sim_steps += len(adapters)
    out = []
    for e, log in enumerate(logs):
        ids = sorted({i for step in boxes[e] for i in step})
        corners = np.zeros((len(ids), h, 4, 2))
        valid = np.zeros((len(ids), h), bool)
        for j, step in enumerate(boxes[e]):
            for r, i in enumerate(ids):
                if i in step:
                    corners[r, j], valid[r, j] = step[i], True
        rec, div, div_ok, costs = score_executed(log, ego_xy[e], ego_heading[e], corners, valid, failures[e] / replans, dt)
        rec["highway_crashed"] = bool(crashed[e])  # highway-env's own collision flag, for comparison
        out.append(SceneResult(e, log.scenario_id, open_records[e], rec, ol_err[e][0], ol_err[e][1], div, div_ok,
                               replans, costs.overlap[0], costs.offroad[0]))
    for a in adapters:
        a.close()
    timing.sim_s = time.perf_counter() - start - timing.policy_s
    return out, timing
