"""`python -m learner`: the SFT stage (--stage sft) or the RLFT learner (default, from the newest SFT checkpoint)."""
from __future__ import annotations

import argparse
import sys

from magnified.config import add_config_args, config_from_args, describe
from magnified.errors import add_debug_flag, run_command
from magnified.io.run_dir import claim_run_dir, latest_checkpoint
from learner.ranks import check_world_size, is_rank_zero, resuming

SFT_RUN = "runs/sft"
NO_SFT_CHECKPOINT = f"""no SFT checkpoint under {SFT_RUN}/checkpoints, and RLFT starts from one. Make one first:
  python -m sim.make_scenes            # writes data/synthetic/train and data/synthetic/eval
  python -m learner --stage sft        # trains and writes {SFT_RUN}/checkpoints/step_NNNNNNN/
then run `python -m learner` again, or name a checkpoint with --init CKPT."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m learner", description=__doc__)
    p.add_argument("--stage", choices=("sft", "rlft"), default="rlft", help="sft: train from logs; rlft (default): serve actors")
    add_config_args(p)
    p.add_argument("--scenes", default=None, nargs="+", metavar="GLOB",
                   help="training scene shards: globs or paths, several allowed (default: data.train_glob)")
    p.add_argument("--eval-scenes", default=None, nargs="+", metavar="GLOB",
                   help="held-out scene shards for open-loop eval: globs or paths (default: data.eval_glob)")
    p.add_argument("--out", default=None, metavar="RUN", help=f"run directory (default: {SFT_RUN} for sft, runs/rlft for rlft)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint under RUN")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in a RUN that already has checkpoints, moving the old run aside to RUN.old-<time>")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this (absolute) step")
    p.add_argument("--init", default=None, metavar="CKPT", help=f"initial weights (rlft default: newest under {SFT_RUN})")
    p.add_argument("--serial", action="store_true",
                   help="rlft: sample rollouts in this process instead of serving `python -m actors` (no network)")
    p.add_argument("--help-config", action="store_true", help="list every config key with its default and meaning")
    add_debug_flag(p)
    args = p.parse_args(argv)
    if args.eval_scenes is not None:  # --eval-scenes "" means none
        args.eval_scenes = [g for g in args.eval_scenes if g] or ""
    if args.max_steps is not None and args.max_steps < 0:
        p.error(f"--max-steps must be >= 0, not {args.max_steps}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.help_config:
        for key, default, text in describe():
            print(f"{key} = {default!r}\n    {text}")
        return 0
    cfg = config_from_args(args)
    check_world_size(cfg, args.stage)  # under torchrun, each rank takes an equal share of every batch
    args.out = args.out or (SFT_RUN if args.stage == "sft" else "runs/rlft")
    if args.stage == "rlft" and args.init is None and not args.resume:
        newest = latest_checkpoint(SFT_RUN)
        if newest is None:
            print(NO_SFT_CHECKPOINT, file=sys.stderr)
            return 2
        args.init = str(newest)
    # One learner per run directory; under torchrun only rank 0 writes the run, and a restart resumes. The
    # claim comes before torch loads, so a second learner on a live run is refused at once.
    lock = claim_run_dir(args.out, resuming(args.resume, args.out), args.overwrite) if is_rank_zero() else None
    try:
        if args.stage == "sft":
            from learner.sft import main as sft_main  # heavy: torch, after the claim
            return sft_main(args, cfg)
        from learner.rlft import main as rlft_main  # heavy: torch, after the claim
        return rlft_main(args, cfg)
    finally:
        if lock is not None:
            lock.release()


if __name__ == "__main__":
    sys.exit(run_command(main))
