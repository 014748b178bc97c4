"""`python -m sim.make_scenes`: write WOMD Scenario TFRecord shards from a scene source (synthetic or highway-env).

With no arguments it writes the default train split (data.train_dir, data.num_train_scenes, data.seed) and
eval split (data.eval_dir, data.num_eval_scenes, data.seed + 1_000_003). The same seed gives identical bytes.
"""
from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import re
import sys
import time
from pathlib import Path
from typing import Callable, Iterator

from tqdm import tqdm

from magnified.config import ConfigError, add_config_args, config_from_args
from magnified.types.scene import Scene
from sim.scenes.womd import write_scenes
from sim.scenes.synthetic.generate import generate_scenes
from magnified.errors import add_debug_flag, run_command

EVAL_SEED_OFFSET = 1_000_003
SHARD_NAME = "scenes.tfrecord-{:05d}-of-{:05d}"
_SHARD_RE = re.compile(r"scenes\.tfrecord-\d{5}-of-\d{5}$")


def _synthetic(num_scenes: int, seed: int, env_id: str) -> Iterator[Scene]:
    return generate_scenes(num_scenes, seed)


def _highway(num_scenes: int, seed: int, env_id: str) -> Iterator[Scene]:
    from sim.scenes.highway.recording import record_scenes  # imported lazily: highway-env is heavy
    return record_scenes(env_id, num_scenes, seed)


SCENE_SOURCES: dict[str, Callable[[int, int, str], Iterator[Scene]]] = {"synthetic": _synthetic, "highway": _highway}


def shard_paths(out_dir: str | Path, num_scenes: int, scenes_per_shard: int) -> list[Path]:
    """DIR/scenes.tfrecord-0000k-of-0000K for ceil(num_scenes / scenes_per_shard) shards."""
    if scenes_per_shard < 1:
        raise ConfigError(f"scenes_per_shard must be >= 1, got {scenes_per_shard}")
    num = max(1, -(-num_scenes // scenes_per_shard))
    return [Path(out_dir) / SHARD_NAME.format(k, num) for k in range(num)]


def write_split(out_dir: str | Path, scenes: Iterator[Scene], num_scenes: int, scenes_per_shard: int,
                desc: str = "scenes") -> list[Path]:
    """Write num_scenes scenes into shards under out_dir (replacing older shards there); returns the paths."""
    paths = shard_paths(out_dir, num_scenes, scenes_per_shard)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.iterdir():  # shards of an earlier run with another shard count would mix into globs
        if _SHARD_RE.match(old.name) and old not in paths:
            old.unlink()
    stream = iter(tqdm(scenes, total=num_scenes, desc=desc, unit="scene", file=sys.stderr, mininterval=0.5))
    for k, path in enumerate(paths):
        count = min(scenes_per_shard, num_scenes - k * scenes_per_shard)
        offsets = write_scenes(path, itertools.islice(stream, count))
        if len(offsets) != count:
            raise RuntimeError(f"{path}: the scene source ended after {k * scenes_per_shard + len(offsets)} "
                               f"of {num_scenes} scenes")
    return paths


def make_split(source: str, out_dir: str | Path, num_scenes: int, seed: int, scenes_per_shard: int,
               env_id: str = "highway-v0") -> str:
    """Generate and write one split; returns its summary line."""
    if source not in SCENE_SOURCES:
        raise ConfigError(f"unknown scene source {source!r} (make_scenes knows: {', '.join(SCENE_SOURCES)})")
    if num_scenes < 1:
        raise ConfigError(f"--num-scenes must be >= 1, got {num_scenes}")
    start = time.perf_counter()
    paths = write_split(out_dir, SCENE_SOURCES[source](num_scenes, seed, env_id), num_scenes, scenes_per_shard,
                        desc=f"{source} -> {out_dir}")
    took = time.perf_counter() - start
    size = sum(p.stat().st_size for p in paths)
    shards = f"{len(paths)} shard{'s' if len(paths) != 1 else ''}"
    return (f"wrote {num_scenes} {source} scenes (seed {seed}) to {out_dir}: {shards}, "
            f"{size / 1e6:.1f} MB, {took:.1f} s ({num_scenes / max(took, 1e-9):.1f} scenes/s)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.make_scenes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", help="output directory; without it the default train and eval splits are written")
    parser.add_argument("--num-scenes", type=int, help="scenes to write (default: data.num_train_scenes)")
    parser.add_argument("--seed", type=int, help="generator seed (default: data.seed)")
    parser.add_argument("--source", choices=sorted(SCENE_SOURCES), help="scene source (default: data.source)")
    parser.add_argument("--env", help="highway-env id for --source highway (default: data.highway_env)")
    parser.add_argument("--workers", type=int, default=2,
                        help="processes writing the train and eval splits side by side (default: 2; 1 = one after the other)")
    add_config_args(parser)
    add_debug_flag(parser)
    args = parser.parse_args(argv)
    try:
        data = config_from_args(args).data
        source, env_id = args.source or data.source, args.env or data.highway_env
        seed = data.seed if args.seed is None else args.seed
        num = data.num_train_scenes if args.num_scenes is None else args.num_scenes
        if args.out:
            splits = [(args.out, num, seed)]
        else:
            splits = [(data.train_dir, num, seed),
                      (data.eval_dir, data.num_eval_scenes, seed + EVAL_SEED_OFFSET)]
        jobs = [(source, out_dir, n, split_seed, data.scenes_per_shard, env_id) for out_dir, n, split_seed in splits]
        if len(jobs) == 1 or args.workers <= 1:
            for job in jobs:
                print(make_split(*job), flush=True)
        else:  # the two splits side by side, one process each: each split's bytes depend only on its seed
            with mp.get_context("spawn").Pool(min(args.workers, len(jobs))) as pool:
                for line in pool.starmap(make_split, jobs):
                    print(line, flush=True)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
