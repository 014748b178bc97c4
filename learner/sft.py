"""The SFT stage: teacher-forced training on logged driving, open-loop eval, checkpoints and resume."""
from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from magnified.io.checkpoint import (CheckpointError, checkpoint_dir, latest_checkpoint, load_optimizer_state, load_train_weights, restore_rng, save_checkpoint)
from magnified.policy.loading import load_checkpoint
from magnified.config import Config, SFTConfig
from magnified.inputs.example import collate, make_example
from magnified.metrics.planning import ade_fde, logged_future
from magnified.policy.base import Policy, configure_threads, pick_device, sft_loss
from magnified.policy.registry import build_policy
from magnified.types.route import with_route
from magnified.types.scene import Scene
from magnified.inputs.tokenizer import build_tokenizer
from magnified.policy.planner import ModelPlanner
from magnified.inputs.codec import upsample
from sim.eval.baselines import ConstantVelocityPlanner
from sim.scenes.womd import SceneDataset
from learner.averaging import WeightAverage
from learner.distributed import SINGLE, DataParallel, TeacherForced, resuming


def lr_at(step: int, sft: SFTConfig) -> float:
    """The paper's schedule for update `step` (1-based): linear warm-up to lr_peak over
    warmup_steps, then lr_peak * sqrt(decay_scale_steps / step)."""
    if step <= sft.warmup_steps:
        return sft.lr_peak * step / max(sft.warmup_steps, 1)
    return sft.lr_peak * math.sqrt(sft.decay_scale_steps / step)


# ----------------------------------------------------------------------------- data


class SFTData(torch.utils.data.Dataset):
    """Examples by *sample position*: position p is scene perm_e[p mod n] of epoch e = p // n, with one
    seeded permutation per epoch, so the order depends only on (seed, position) and a resume at
    samples_seen continues exactly where the run stopped."""

    def __init__(self, scenes: Any, cfg: Config, tokenizer: Any):
        self.scenes, self.cfg, self.tokenizer = scenes, cfg, tokenizer
        self.num_scenes = len(scenes)
        if self.num_scenes == 0:
            raise ValueError("SFT needs at least one training scene")
        self._perms: dict[int, np.ndarray] = {}
        # Without jitter a scene always makes the same example: keep them (in each worker), up to cache_mb.
        self._cache: dict[int, Any] = {}
        self._cache_bytes = 0

    def scene_index(self, position: int) -> int:
        epoch, i = divmod(int(position), self.num_scenes)
        if epoch not in self._perms:
            self._perms = {epoch: np.random.default_rng([self.cfg.sft.seed, epoch]).permutation(self.num_scenes)}
        return int(self._perms[epoch][i])

    def __len__(self) -> int:  # positions are unbounded; DataLoader only needs this for samplers we don't use
        return self.num_scenes

    def __getitem__(self, position: int):
        index = self.scene_index(position)
        jitter = self.cfg.sft.time_index_jitter
        if jitter > 0:
            scene = jittered(self.scenes[index], np.random.default_rng([self.cfg.sft.seed, 1, int(position)]), jitter)
            return make_example(scene, self.cfg, self.tokenizer)
        if index in self._cache:
            return self._cache[index]
        example = make_example(self.scenes[index], self.cfg, self.tokenizer)
        size = example.raster.nbytes + 8 * (len(example.prompt_ids) + len(example.target_ids)) + 1024
        if self._cache_bytes + size <= self.cfg.sft.cache_mb * 2 ** 20:
            self._cache[index] = example
            self._cache_bytes += size
        return example


def jittered(scene: Scene, rng: np.random.Generator, jitter: int) -> Scene:
    """The scene at a current time shifted by up to +-jitter steps (where the SDC is valid), route rebuilt."""
    t0 = scene.current_time_index
    valid = scene.tracks.valid[scene.sdc_index]
    choices = [t for t in range(t0 - jitter, t0 + jitter + 1) if 1 <= t < scene.num_steps - 1 and valid[t]]
    t = int(rng.choice(choices)) if choices else t0
    return with_route(dataclasses.replace(scene.with_current_time(t), route=None)) if t != t0 else scene


class BatchPositions(torch.utils.data.Sampler):
    """Yields num_batches lists of consecutive sample positions from `start`: of each, rank `rank`'s share of `world`."""

    def __init__(self, start: int, batch_size: int, num_batches: int, rank: int = 0, world: int = 1):
        self.start, self.batch_size, self.num_batches = start, batch_size, num_batches
        self.share, self.rank = batch_size // world, rank

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self):
        for b in range(self.num_batches):
            first = self.start + b * self.batch_size + self.rank * self.share
            yield list(range(first, first + self.share))


class Collate:
    """collate() to torch tensors (a class, so worker processes can pickle it)."""

    def __init__(self, pad_id: int):
        self.pad_id = pad_id

    def __call__(self, examples: list) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v) for k, v in collate(examples, self.pad_id).items()}


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # workers make rasters; the trainer owns the cores' BLAS threads


def make_loader(data: SFTData, start: int, batch_size: int, num_batches: int, num_workers: int, rank: int = 0,
                world: int = 1):
    return torch.utils.data.DataLoader(
        data, batch_sampler=BatchPositions(start, batch_size, num_batches, rank, world),
        collate_fn=Collate(data.tokenizer.pad_id),
        num_workers=num_workers, worker_init_fn=_worker_init if num_workers else None,
        prefetch_factor=4 if num_workers else None)


# ----------------------------------------------------------------------------- open-loop eval


def _score(plans_out_hz: list[np.ndarray], scenes: list[Scene], cfg: Config) -> dict[str, np.ndarray]:
    """ADE/FDE at 3/5/8 s of plans (N, 2) at output_hz against each scene's log at sim_hz."""
    tr = cfg.trajectory
    steps = int(round(tr.horizon_s * tr.sim_hz))
    plans = np.stack([upsample(p, tr.output_hz, tr.sim_hz) for p in plans_out_hz])  # (B, T, 2)
    logs, oks = zip(*(logged_future(s, steps) for s in scenes))
    logs = np.stack([s.ego_frame().to_local(log) for s, log in zip(scenes, logs)])  # (B, T, 2) ego frame
    res = ade_fde(plans, logs, np.stack(oks), hz=tr.sim_hz)
    return {k: np.where(m.valid, m.value, np.nan) for k, m in res.items()}


@torch.no_grad()
def plan_greedy(policy: Policy, tokenizer: Any, cfg: Config, scenes: list[Scene]) -> tuple[list[np.ndarray], list[bool]]:
    """Greedy plans (N, 2) at output_hz and parse success for `scenes` (one batch), through the planner
    the actors and the evaluator use."""
    results = ModelPlanner(policy, tokenizer, cfg).plan(scenes, greedy=True)
    return [r.xy for r in results], [r.parse_ok for r in results]


def constant_velocity_plans(scenes: list[Scene], cfg: Config) -> list[np.ndarray]:
    """The constant-velocity baseline at output_hz (sim.eval.baselines, the evaluator's own baseline)."""
    return [r.xy for r in ConstantVelocityPlanner(cfg).plan(scenes)]


def evaluate_open_loop(policy: Policy, tokenizer: Any, cfg: Config, scenes: list[Scene],
                       batch_size: int = 64) -> dict[str, float]:
    """Greedy open-loop metrics on `scenes`: ADE/FDE@3/5/8 s [m], parse-failure rate, and the
    constant-velocity baseline's ADE@8s on the same scenes (cv_ade_8s) for comparison."""
    was_training = policy.training
    policy.eval()
    plans, ok = [], []
    for i in range(0, len(scenes), batch_size):
        p, o = plan_greedy(policy, tokenizer, cfg, scenes[i:i + batch_size])
        plans += p
        ok += o
    policy.train(was_training)
    model = _score(plans, scenes, cfg)
    cv = _score(constant_velocity_plans(scenes, cfg), scenes, cfg)
    out = {k: float(np.nanmean(v)) for k, v in model.items()}
    out["parse_failure_rate"] = float(1.0 - np.mean(ok))
    out["cv_ade_8s"] = float(np.nanmean(cv["ade_8s"]))
    out["ade_8s_vs_cv"] = out["ade_8s"] / out["cv_ade_8s"] if out["cv_ade_8s"] > 0 else float("nan")
    out["num_scenes"] = len(scenes)
    return out


# ----------------------------------------------------------------------------- training


def ema_decay(cfg: Config) -> float:
    return float(cfg.sft.ema_decay)


@dataclass
class SFTResult:
    """What a run did: final step, per-step losses of this process, last eval, last checkpoint."""

    step: int
    losses: list[float] = field(default_factory=list)
    eval: dict[str, float] = field(default_factory=dict)
    checkpoint: Path | None = None
    wall_s: float = 0.0


def make_optimizer(policy: torch.nn.Module, sft: SFTConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices only (not on biases, norms or position tables' 1-D parts)."""
    decay = [p for p in policy.parameters() if p.requires_grad and p.dim() >= 2]
    other = [p for p in policy.parameters() if p.requires_grad and p.dim() < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": sft.weight_decay},
                              {"params": other, "weight_decay": 0.0}], lr=sft.lr_peak, betas=(0.9, 0.95))


def _load_eval_scenes(glob: str, cfg: Config) -> list[Scene]:
    if cfg.sft.eval_scenes <= 0 or not glob:
        return []
    data = SceneDataset(glob, skip_bad=cfg.data.skip_bad_records)
    return [data[i] for i in range(min(cfg.sft.eval_scenes, len(data)))]


def train_sft(cfg: Config, scenes_glob: str, out_dir: str | Path, eval_glob: str | None = None,
              resume: bool = False, max_steps: int | None = None, init: str | None = None,
              progress: bool = True, dp: DataParallel = SINGLE) -> SFTResult:
    """Run (or resume) SFT, writing RUN/checkpoints/step_NNNNNNN/ and RUN/tb; returns an SFTResult.
    Under torchrun (dp), each rank trains on its share of every batch, and rank 0 alone writes."""
    from tqdm import tqdm

    t_start = time.time()
    out = Path(out_dir)
    device = pick_device()
    if device.type == "cpu":
        configure_threads(cfg.sft.num_workers, cfg.sft.threads)
    state: dict[str, Any] = {"step": 0, "samples_seen": 0}
    resume_from = latest_checkpoint(out) if resume else None
    if resume and resume_from is None:
        raise CheckpointError(f"--resume: no checkpoint under {out / 'checkpoints'}; run without --resume to start")
    if resume_from is not None:
        loaded = load_checkpoint(resume_from, device=device)
        policy, tokenizer, ckpt_cfg, saved = loaded.policy, loaded.tokenizer, loaded.cfg, loaded.state
        cfg = dataclasses.replace(ckpt_cfg, sft=cfg.sft, data=cfg.data)  # the model and inputs stay the checkpoint's
        state = {"step": int(saved["step"]), "samples_seen": int(saved["data_position"]["samples_seen"])}
    elif init:
        loaded = load_checkpoint(init, device=device)
        policy, tokenizer = loaded.policy, loaded.tokenizer
    else:
        torch.manual_seed(cfg.sft.seed)
        tokenizer = build_tokenizer(cfg.tokenizer)
        policy = build_policy(cfg, tokenizer, device=device)
    sft = cfg.sft
    # model.safetensors holds the deployed model: the weight average when there is one, whose raw
    # training weights then come from train_weights.safetensors.
    average = WeightAverage(policy, ema_decay(cfg)) if ema_decay(cfg) > 0 else None
    if resume_from is not None:
        load_train_weights(resume_from, policy)
    optimizer = make_optimizer(policy, sft)
    if resume_from is not None:
        load_optimizer_state(resume_from, optimizer)
        restore_rng(saved["rng"])
    else:
        torch.manual_seed(sft.seed)
    deployed = average.model if average is not None else policy

    last = min(sft.steps, max_steps) if max_steps is not None else sft.steps
    data = SFTData(SceneDataset(scenes_glob, skip_bad=cfg.data.skip_bad_records), cfg, tokenizer)
    eval_scenes = _load_eval_scenes(eval_glob if eval_glob is not None else cfg.data.eval_glob, cfg)
    loader = make_loader(data, state["samples_seen"], sft.batch_size, max(last - state["step"], 0), sft.num_workers,
                         dp.rank, dp.world)
    writer = dp.summary_writer(out / "tb", purge_step=state["step"] + 1 if state["step"] else None)
    train_forward = dp.wrap(TeacherForced(policy))  # plain cross-entropy; the grammar acts when decoding
    result = SFTResult(step=state["step"], checkpoint=resume_from)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda")
    bar = tqdm(total=last, initial=state["step"], desc="sft", disable=not progress, mininterval=1.0, file=sys.stderr)

    def checkpoint() -> None:
        if not dp.is_main:
            return
        st = {"step": state["step"], "policy_version": state["step"], "stage": "sft", "ema_decay": ema_decay(cfg),
              "data_position": {"samples_seen": state["samples_seen"], "num_scenes": data.num_scenes,
                                "seed": sft.seed}, "lr": lr_at(max(state["step"], 1), sft)}
        result.checkpoint = save_checkpoint(checkpoint_dir(out, state["step"]), deployed, tokenizer, cfg, st, optimizer,
                                            train_weights=policy if average is not None else None)

    evaluated_at = [-1]

    def evaluate() -> None:
        if not eval_scenes:
            return
        evaluated_at[0] = state["step"]
        result.eval = evaluate_open_loop(deployed, tokenizer, cfg, eval_scenes)
        for k, v in result.eval.items():
            writer.add_scalar(f"eval/{k}", v, state["step"])
        bar.write(f"step {state['step']}: " + " ".join(f"{k}={result.eval[k]:.3f}" for k in
                                                       ("ade_3s", "ade_8s", "cv_ade_8s", "parse_failure_rate")))

    policy.train()
    try:
        for batch in loader:
            step = state["step"] + 1
            lr = lr_at(step, sft)
            for group in optimizer.param_groups:
                group["lr"] = lr
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            with autocast:
                logits = train_forward(batch["images"], batch["prompt_ids"], batch["prompt_mask"], batch["target_ids"])
                loss = sft_loss(logits, batch["target_ids"], batch["target_mask"]) * dp.token_share(batch["target_mask"])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), sft.grad_clip)
            optimizer.step()
            if average is not None:
                average.update(policy, step)
            state["step"], state["samples_seen"] = step, state["samples_seen"] + sft.batch_size
            loss_value = float(dp.mean(loss.detach()))
            result.losses.append(loss_value)
            writer.add_scalar("train/loss", loss_value, step)
            writer.add_scalar("train/lr", lr, step)
            writer.add_scalar("train/grad_norm", float(grad_norm), step)
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.3f}", lr=f"{lr:.2e}", refresh=False)
            if sft.eval_every > 0 and step % sft.eval_every == 0 and step != last:
                evaluate()
            if sft.ckpt_every > 0 and step % sft.ckpt_every == 0 and step != last:
                checkpoint()
    except KeyboardInterrupt:  # SIGINT: keep the finished steps, then stop
        bar.write(f"interrupted at step {state['step']}: saving a checkpoint")
        checkpoint()
        writer.close()
        raise
    finally:
        bar.close()
    if evaluated_at[0] != state["step"]:
        evaluate()
    if result.checkpoint is None or result.checkpoint.resolve() != checkpoint_dir(out, state["step"]).resolve():
        checkpoint()
    writer.close()
    result.step = state["step"]
    result.wall_s = time.time() - t_start
    return result


def summary(result: SFTResult) -> dict[str, Any]:
    """The final summary printed by `python -m learner --stage sft` and written to RUN/sft_summary.json."""
    tail = result.losses[-20:]
    return {"step": result.step, "checkpoint": str(result.checkpoint) if result.checkpoint else None,
            "wall_s": round(result.wall_s, 1), "final_loss": float(np.mean(tail)) if tail else None,
            "eval": result.eval}


def main(args: Any, cfg: Config) -> int:
    """The SFT stage behind `python -m learner --stage sft` (under torchrun: data-parallel)."""
    dp = DataParallel.start()  # rank 0 alone evaluates (others get no eval scenes) and shows progress
    result = train_sft(cfg, args.scenes or cfg.data.train_glob, args.out or "runs/sft",
                       eval_glob=(args.eval_scenes if args.eval_scenes is not None else cfg.data.eval_glob) if dp.is_main
                       else "", resume=resuming(args.resume, args.out or "runs/sft"), max_steps=args.max_steps,
                       init=args.init, progress=dp.is_main, dp=dp)
    dp.close()
    if not dp.is_main:
        return 0
    info = summary(result)
    out = Path(args.out or "runs/sft")
    (out / "sft_summary.json").write_text(json.dumps(info, indent=2))
    ev = result.eval
    if ev:
        print(f"SFT done: step {result.step} in {result.wall_s:.0f} s; open-loop on {ev['num_scenes']} eval scenes: "
              f"ADE@3/5/8s {ev['ade_3s']:.2f}/{ev['ade_5s']:.2f}/{ev['ade_8s']:.2f} m, "
              f"FDE@8s {ev['fde_8s']:.2f} m, parse failures {100 * ev['parse_failure_rate']:.1f}%, "
              f"constant velocity ADE@8s {ev['cv_ade_8s']:.2f} m"
              + (f" ({100 * abs(1 - ev['ade_8s_vs_cv']):.0f}% {'lower' if ev['ade_8s_vs_cv'] <= 1 else 'higher'})"
                 if ev["cv_ade_8s"] > 0.1 else ""))
    else:
        print(f"SFT done: step {result.step} in {result.wall_s:.0f} s (no eval scenes)")
    print(json.dumps(info))
    return 0
