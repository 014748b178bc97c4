"""Benchmark: distributed RLFT rollouts/s with the learner on 1 CPU thread (rl.threads = 1, the default) against
the learner on every core (rl.threads = 0 with no OMP_NUM_THREADS), 2 actor processes of 1 thread each beside it.

On a machine whose cores the actors share, a learner with a thread per core oversubscribes them: OpenMP
threads spin while they wait for each other. Each trial is a real `python -m learner` + `python -m actors --n 2`
over loopback Zenoh (benchmarks/rlft.py's distributed_run), the two settings in ABBA order.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.rlft import DEFAULT_SCENES, child_env, distributed_run, tiny_checkpoint  # noqa: E402
from magnified.io.checkpoint import latest_checkpoint  # noqa: E402

SETTINGS = {"all cores": ("rl.threads=0",), "1 thread": ("rl.threads=1",)}


def learner_env(setting: str) -> dict:
    env = child_env()
    if setting == "all cores":
        env.pop("OMP_NUM_THREADS", None)  # torch then takes every core
    return env


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/default.toml", help="learner/actor config")
    p.add_argument("--ckpt", default=None, help="SFT checkpoint (default: newest under runs/sft, else a tiny one)")
    p.add_argument("--scenes", default=None, help="train scene glob (default: data/synthetic/train/*, or the tiny one's)")
    p.add_argument("--steps", type=int, default=16, help="learner steps per run")
    p.add_argument("--warmup", type=int, default=3, help="first steps left out of the rate")
    p.add_argument("--trials", type=int, default=2, help="runs per setting, ABBA order; the median is reported")
    p.add_argument("--timeout", type=float, default=600.0, help="[s] per run")
    args = p.parse_args()
    config = str(Path(args.config).resolve())
    rates: dict[str, list[float]] = {name: [] for name in SETTINGS}
    with tempfile.TemporaryDirectory(prefix="bench_threads_") as d:
        ckpt, scenes = (Path(args.ckpt) if args.ckpt else latest_checkpoint(ROOT / "runs" / "sft")), None
        if ckpt is None:
            ckpt, scenes = tiny_checkpoint(Path(d))
        elif not (ckpt / "state.json").is_file():
            sys.exit(f"error: --ckpt {ckpt}: not a checkpoint directory (no state.json)")
        scenes = args.scenes or scenes or str(DEFAULT_SCENES / "*")
        print(f"checkpoint {ckpt}; scenes {scenes}; {os.cpu_count()} CPUs", flush=True)
        for trial in range(args.trials):
            order = list(SETTINGS) if trial % 2 == 0 else list(SETTINGS)[::-1]
            for name in order:
                load = os.getloadavg()[0]
                r = distributed_run(config, ckpt, scenes, 2, args.steps, args.warmup,
                                    Path(d) / f"t{trial}_{name.replace(' ', '_')}", args.timeout,
                                    learner_set=SETTINGS[name], learner_env=learner_env(name))
                rates[name].append(r["rollouts_per_s"])
                print(f"trial {trial}, learner on {name}: {r['rollouts_per_s']:.2f} rollouts/s trained (steps "
                      f"{r['start']}..{r['steps']}, {r['window_s']:.1f} s), {r['dropped_stale']} stale-dropped; "
                      f"load {load:.1f} -> {os.getloadavg()[0]:.1f}", flush=True)
    base, one = (statistics.median(rates[name]) for name in ("all cores", "1 thread"))
    print(f"median of {args.trials}: all cores {base:.2f} rollouts/s, 1 thread {one:.2f} rollouts/s, "
          f"ratio {one / base:.3f}")
    print(json.dumps({"name": "rlft_rollouts_per_s_learner_1_thread", "value": round(one, 3), "unit": "rollouts/s",
                      "baseline": "learner on every core (rl.threads = 0), 2 actors, same run",
                      "baseline_value": round(base, 3), "ratio": round(one / base, 3)}))


if __name__ == "__main__":
    main()
