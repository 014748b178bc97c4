"""`python -m learner`: the SFT stage (--stage sft) or the RLFT learner (default, from the newest SFT checkpoint)."""
from __future__ import annotations

import argparse
import sys

from magnified.config import ConfigError, add_config_args, config_from_args, describe
from learner.sft import main as sft_main
from magnified.io.checkpoint import CheckpointError
from magnified.io.checkpoint import latest_checkpoint
import learner.rlft
from learner.distributed import check_world_size

SFT_RUN = "runs/sft"
NO_SFT_CHECKPOINT = f"""no SFT checkpoint under {SFT_RUN}/checkpoints, and RLFT starts from one. Make one first:
  python -m sim.make_scenes            # writes data/synthetic/train and data/synthetic/eval
  python -m learner --stage sft        # trains and writes {SFT_RUN}/checkpoints/step_NNNNNNN/
then run `python -m learner` again, or name a checkpoint with --init CKPT."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m learner", description=__doc__)
    p.add_argument("--stage", choices=("sft", "rlft"), default="rlft", help="sft: train from logs; rlft (default): serve actors")
    add_config_args(p)
    p.add_argument("--scenes", default=None, metavar="GLOB", help="training scenes (default: data.train_glob)")
    p.add_argument("--eval-scenes", default=None, metavar="GLOB", help="held-out scenes for open-loop eval (default: data.eval_glob)")
    p.add_argument("--out", default=None, metavar="RUN", help=f"run directory (default: {SFT_RUN} for sft, runs/rlft for rlft)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint under RUN")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this (absolute) step")
    p.add_argument("--init", default=None, metavar="CKPT", help=f"initial weights (rlft default: newest under {SFT_RUN})")
    p.add_argument("--serial", action="store_true",
                   help="rlft: sample rollouts in this process instead of serving `python -m actors` (no network)")
    p.add_argument("--help-config", action="store_true", help="list every config key with its default and meaning")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.help_config:
        for key, default, text in describe():
            print(f"{key} = {default!r}\n    {text}")
        return 0
    try:
        cfg = config_from_args(args)
        check_world_size(cfg, args.stage)  # under torchrun, each rank takes an equal share of every batch
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.stage == "sft":
        args.out = args.out or SFT_RUN
        try:
            return sft_main(args, cfg)
        except (CheckpointError, FileNotFoundError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.init is None and not args.resume:
        newest = latest_checkpoint(SFT_RUN)
        if newest is None:
            print(NO_SFT_CHECKPOINT, file=sys.stderr)
            return 2
        args.init = str(newest)
    args.out = args.out or "runs/rlft"
    return learner.rlft.main(args, cfg)


if __name__ == "__main__":
    sys.exit(main())
