"""Sampled-plan cost: K plans per scene sampled at the RL temperature, scored open loop against the log.

This is the quantity RLFT optimises (the expected cost of a sampled plan), and it is a continuous per-scene
outcome, so a paired test on it has far more power than one on the median plan's 0/1 rates.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from magnified.metrics.planning import scene_metrics
from magnified.policy.base import Planner
from magnified.policy.planner import ModelPlanner
from magnified.types.scene import Scene
from sim.eval.closed_loop import EvalSettings, LogReplayWorld, Timing, call_planner, plan_to_world
from sim.eval.results import SceneResult

SAMPLE_KEYS = ("overlap_rate", "offroad_rate", "overlap_count", "ade_8s", "parse_failure_rate")  # per-scene means


def sampling_planner(planner: Planner) -> ModelPlanner:
    """The same model, sampling at rl.temperature instead of decoding the median plan."""
    if not isinstance(planner, ModelPlanner):
        raise NotImplementedError(f"--samples needs a checkpoint policy; {type(planner).__name__} writes no samples")
    cfg = dataclasses.replace(planner.cfg, eval=dataclasses.replace(planner.cfg.eval, greedy=False))
    return ModelPlanner(planner.policy, planner.tokenizer, cfg)


def sample_means(scenes: list[Scene], sampler: Planner, k: int, settings: EvalSettings, seed: int,
                 timing: Timing) -> list[dict]:
    """Per scene {"k": K, key: mean over the K sampled plans} for SAMPLE_KEYS (a key's mean over its valid plans)."""
    seen = LogReplayWorld(scenes, settings).observe(False, 0)  # what the t0 plan sees: the logged past
    results = call_planner(sampler, seen, seed, timing, samples=k)  # B * K plans, one encoding per scene
    out = []
    for i, scene in enumerate(scenes):
        sums, counts = dict.fromkeys(SAMPLE_KEYS, 0.0), dict.fromkeys(SAMPLE_KEYS, 0)
        for j in range(k):
            r = results[i * k + j]
            plan, ok = plan_to_world(r, seen[i], settings)
            rec = scene_metrics(scene, plan, ok, parse_failed=not r.parse_ok, hz=settings.sim_hz)
            for key in SAMPLE_KEYS:
                if rec.get(f"{key}_valid", True) and rec[key] is not None and np.isfinite(rec[key]):
                    sums[key] += float(rec[key])
                    counts[key] += 1
        out.append({"k": k, **{key: sums[key] / counts[key] if counts[key] else None for key in SAMPLE_KEYS}})
    return out


def with_samples(results: list[SceneResult], scenes: list[Scene], sampler: Planner, k: int,
                 settings: EvalSettings, timing: Timing) -> list[SceneResult]:
    """The batch's results with each scene's sampled-plan means attached (seeded by its first scene index)."""
    seed = settings.seed * 1_000_003 + results[0].index + 104_729  # not the median plans' seeds
    means = sample_means(scenes, sampler, k, settings, seed, timing)
    return [dataclasses.replace(r, samples=m) for r, m in zip(results, means)]


BEST_OF_K_KEYS = ("overlap_rate", "offroad_rate")


def aggregate_samples(results: list[SceneResult]) -> dict | None:
    """metrics.json's "samples": the mean over scenes of each per-scene mean, and K; None without samples.

    best_of_k_<rate>: the share of scenes where every sampled plan fails that rate, i.e. the rate a pick of the
    best of the K samples (for that rate alone, knowing the log's future) would leave: how far the policy's own
    samples reach, an oracle bound and not a result."""
    rows = [r.samples for r in results if r.samples is not None]
    if not rows:
        return None
    out = {"k": rows[0]["k"], "num_scenes": len(rows)}
    for key in SAMPLE_KEYS:
        vals = [row[key] for row in rows if row.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else None
    for key in BEST_OF_K_KEYS:
        vals = [row[key] for row in rows if row.get(key) is not None]
        out[f"best_of_k_{key}"] = float(np.mean(np.asarray(vals) >= 1.0 - 1e-9)) if vals else None
    return out
