"""`python -m sim.closed_loop_eval`: open- and closed-loop evaluation of a policy, with plots and videos.

Batching and workers: scenes are cut into batches of eval.batch_size in file order; every batch
runs its scenes in lockstep and plans them with one planner call per re-plan. With --workers W,
W spawned processes each load the planner once and take whole batches, so the batches (and hence
the results) are the same for any W; the main process only gathers results and writes outputs.
Each batch's sampling generator is seeded from (seed, its first scene index), so a run is
deterministic given its seed.
"""
from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

from magnified.config import Config, ConfigError, add_config_args, config_from_args, to_dict
from sim.eval.closed_loop import EvalSettings, Timing, evaluate_batch
from sim.eval.results import SceneResult, summarize
from sim.eval.baselines import POLICIES, make_planner, policy_name
from magnified.errors import add_debug_flag, run_command
from magnified.io.checkpoint import CheckpointError, latest_checkpoint
from sim.scenes.womd import SceneDataset
from sim.eval import outputs as eval_report, video as vid
from sim.eval.outputs import table
from sim.eval.results import Summary
from sim.eval.samples import aggregate_samples, sampling_planner, with_samples

DEFAULT_RUN = "runs/rlft"  # the newest RLFT checkpoint is evaluated when --policy is not given
LIVE_HIGHWAY = "highway:"  # --scenes highway:ENV_ID runs live highway-env episodes (sim.eval.highway_live)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sim.closed_loop_eval", description=__doc__.splitlines()[0])
    p.add_argument("--policy", default=None,
                   help=f"checkpoint directory, or one of {', '.join(POLICIES)} (default: the newest under {DEFAULT_RUN})")
    p.add_argument("--scenes", default=None, nargs="+", metavar="GLOB",
                   help="globs, directories or files of scene shards, several allowed (default: data.eval_glob), or "
                        "highway:ENV_ID for live highway-env episodes (e.g. highway:highway-v0; no videos, one process)")
    p.add_argument("--out", default=None, help="output directory (default: runs/eval/<policy name>)")
    p.add_argument("--replan-every", type=int, default=None, help="re-plan period K [10 Hz steps] (eval.replan_every)")
    p.add_argument("--agents", choices=("log", "idm"), default=None, help="how other agents move (eval.agents)")
    p.add_argument("--dynamics", choices=("waypoint", "bicycle"), default=None, help="ego dynamics (eval.dynamics)")
    p.add_argument("--num-scenes", type=int, default=None, help="scenes to evaluate, 0 = all (eval.num_scenes)")
    p.add_argument("--video", type=int, default=0, metavar="N", help="write MP4 and MCAP of the first N scenes")
    p.add_argument("--workers", type=int, default=None, help="simulation worker processes (eval.workers)")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (eval.seed)")
    p.add_argument("--samples", type=int, default=None, metavar="K",
                   help="also score K plans per scene sampled at rl.temperature, open loop, and write their per-scene "
                        "means (eval.samples; checkpoint policies only)")
    p.add_argument("--progress-scale", type=float, default=None, metavar="F",
                   help="a control: move each plan's waypoints back along its path to F of their arc length, the same "
                        "plan driven less far (eval.progress_scale; 1 = off; not with --samples)")
    add_config_args(p)
    add_debug_flag(p)
    return p.parse_args(argv)


def resolve_config(args: argparse.Namespace) -> Config:
    """The config with the command-line flags folded into its eval section (so metrics.json records them)."""
    cfg = config_from_args(args)
    flags = {"replan_every": args.replan_every, "agents": args.agents, "dynamics": args.dynamics,
             "num_scenes": args.num_scenes, "workers": args.workers, "seed": args.seed, "samples": args.samples,
             "progress_scale": args.progress_scale}
    return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, **{k: v for k, v in flags.items() if v is not None}))


def default_policy() -> str:
    ckpt = latest_checkpoint(DEFAULT_RUN)
    if ckpt is None:
        raise CheckpointError(
            f"no RLFT checkpoint under {DEFAULT_RUN}/checkpoints. Make one with\n"
            f"  python -m learner --stage sft --scenes data/synthetic/train --out runs/sft\n"
            f"  python -m learner --stage rlft --init runs/sft/checkpoints/step_NNNNNNN --out {DEFAULT_RUN}\n"
            f"or evaluate something else: --policy constant_velocity | log | CHECKPOINT_DIR")
    return str(ckpt)


# ----------------------------------------------------------------------------- running


_WORKER: dict = {}


def _worker_init(policy: str, cfg: Config, scenes_spec: str) -> None:
    torch.set_num_threads(1)
    planner = make_planner(policy, cfg)
    _WORKER.update(planner=planner, dataset=SceneDataset(scenes_spec, skip_bad=cfg.data.skip_bad_records),
                   settings=EvalSettings.from_config(cfg), samples=cfg.eval.samples,
                   sampler=sampling_planner(planner) if cfg.eval.samples > 0 else None)


def _evaluate(scenes: list, planner, sampler, samples: int, settings: EvalSettings, first: int,
              keep: int) -> tuple[list[SceneResult], Timing]:
    """One batch: the re-plan loop, then (with samples > 0) each scene's sampled-plan means."""
    results, timing = evaluate_batch(scenes, planner, settings, first, keep)
    if samples > 0:
        results = with_samples(results, scenes, sampler, samples, settings, timing)
    return results, timing


def _worker_batch(job: tuple[int, list[int], int]) -> tuple[list[SceneResult], Timing]:
    first, indices, keep = job
    w = _WORKER
    return _evaluate([w["dataset"][i] for i in indices], w["planner"], w["sampler"], w["samples"], w["settings"],
                     first, keep)


def run(policy: str, scenes_spec: str | list[str], cfg: Config, video: int = 0,
        progress: bool = True) -> tuple[list[SceneResult], Timing]:
    """Evaluate `policy` on the scenes; returns per-scene results in scene order and the time split."""
    if isinstance(scenes_spec, str) and scenes_spec.startswith(LIVE_HIGHWAY):
        from sim.eval.highway_live import evaluate_highway  # heavy: highway-env takes seconds to import

        if cfg.eval.samples > 0:
            raise NotImplementedError("--samples scores log scenes; live highway-env episodes have no fixed log to sample on")
        n = cfg.eval.num_scenes if cfg.eval.num_scenes > 0 else cfg.data.num_eval_scenes
        env_id = scenes_spec[len(LIVE_HIGHWAY):] or cfg.data.highway_env
        return evaluate_highway(env_id, n, make_planner(policy, cfg), EvalSettings.from_config(cfg))
    if cfg.eval.samples > 0 and cfg.eval.progress_scale != 1.0:
        raise NotImplementedError("--progress-scale re-times the evaluated plans, not the sampled ones: drop --samples")
    dataset = SceneDataset(scenes_spec, skip_bad=cfg.data.skip_bad_records)
    n = len(dataset) if cfg.eval.num_scenes <= 0 else min(cfg.eval.num_scenes, len(dataset))
    if n == 0:
        raise FileNotFoundError(f"no scenes in {scenes_spec!r}")
    bs = max(1, cfg.eval.batch_size)
    jobs = [(s, list(range(s, min(s + bs, n))), video) for s in range(0, n, bs)]
    results: list[SceneResult] = []
    timing = Timing()
    # Made here whatever the worker count: a bad policy fails once, in this process (a worker's initializer
    # that raises makes the pool respawn it forever).
    planner = make_planner(policy, cfg)
    bar = tqdm(total=n, desc="closed-loop eval", unit="scene", disable=not progress, file=sys.stderr)
    if cfg.eval.workers <= 1:
        sampler = sampling_planner(planner) if cfg.eval.samples > 0 else None
        settings = EvalSettings.from_config(cfg)
        for first, idx, keep in jobs:
            res, t = _evaluate([dataset[i] for i in idx], planner, sampler, cfg.eval.samples, settings, first, keep)
            results += res
            timing.add(t)
            bar.update(len(idx))
    else:
        del planner
        ctx = mp.get_context("spawn")
        with ctx.Pool(cfg.eval.workers, initializer=_worker_init, initargs=(policy, cfg, scenes_spec)) as pool:
            for res, t in pool.imap(_worker_batch, jobs):
                results += res
                timing.add(t)
                bar.update(len(res))
    bar.close()
    return results, timing


def write_outputs(out: Path, results: list[SceneResult], timing: Timing, cfg: Config, policy: str,
                  scenes_spec: str, video: int) -> dict:
    """metrics.json, per_scene.jsonl, timing.json, the two plots, and MP4 + MCAP for the first `video` scenes."""

    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    config = {"policy": policy, "scenes": scenes_spec, "horizon_steps": EvalSettings.from_config(cfg).horizon_steps,
              **to_dict(cfg)}
    metrics = eval_report.metrics_json(summary, config, len(results))
    sampled = aggregate_samples(results)
    if sampled is not None:
        metrics["samples"] = sampled
    eval_report.write_json(out / "metrics.json", metrics)
    eval_report.write_per_scene(out / "per_scene.jsonl", results)
    eval_report.write_json(out / "timing.json", dataclasses.asdict(timing))
    name = policy_name(policy)
    title = f"{name}, K={cfg.eval.replan_every}, agents={cfg.eval.agents}, {len(results)} scenes"
    eval_report.plot_divergence(out / "log_divergence.png", summary, cfg.trajectory.sim_hz, title)
    eval_report.plot_metrics(out / "metrics.png", summary, title)
    for r in [r for r in results if r.final_state is not None][:video]:
        images = vid.frames(r.final_state, r.plans)
        stem = f"scene_{r.index:04d}_{_safe(r.scenario_id)}"
        vid.write_mp4(out / "videos" / f"{stem}.mp4", images)
        vid.write_mcap(out / "videos" / f"{stem}.mcap", r.final_state, r.plans, images)
    return metrics


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:60]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        cfg = resolve_config(args)
        EvalSettings.from_config(cfg)
    except (ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    policy = args.policy or default_policy()
    scenes = (args.scenes[0] if len(args.scenes) == 1 else args.scenes) if args.scenes else cfg.data.eval_glob
    out = Path(args.out or f"runs/eval/{policy_name(policy)}")
    t0 = time.perf_counter()
    try:
        results, timing = run(policy, scenes, cfg, video=max(args.video, 0))
    except NotImplementedError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    metrics = write_outputs(out, results, timing, cfg, policy, scenes, max(args.video, 0))

    print(table(Summary(metrics["open_loop"], metrics["closed_loop"], metrics["compounding"])))
    m = metrics.get("samples") or {}
    if all(m.get(key) is not None for key in ("overlap_rate", "offroad_rate", "best_of_k_overlap_rate",
                                               "best_of_k_offroad_rate")):
        print(f"{m['k']} sampled plans a scene: overlap rate {m['overlap_rate']:.4f}, off-road rate "
              f"{m['offroad_rate']:.4f}; every sample fails in {m['best_of_k_overlap_rate']:.4f} / "
              f"{m['best_of_k_offroad_rate']:.4f} of scenes (the best of the {m['k']}, an oracle bound)")
    total = time.perf_counter() - t0
    print(f"{len(results)} scenes in {total:.1f} s (policy {timing.policy_s:.2f} s, simulation {timing.sim_s:.2f} s); "
          f"wrote {out}/metrics.json")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
