"""`python -m experiments.reproduce`: the paper's experiments at the embedded scale, over several seeds.

The grid (each cell once per seed):
  SFT          sft (the default), blackout (black images), no_route (prompt without the route)
  RLFT         from each seed's default SFT: w_o in {0, 0.25, 0.5, 0.75, 1}, alpha in {0, 0.1, 0.3, 0.5, 0.7},
               token- vs sequence-level reward (w_o = 0.5, alpha = 0.7, token is the shared default cell),
               and two controls: no reward (reward.scale = 0) and shuffled rewards (reward.shuffle);
               the claim's cells (w_o = 0.5 and both controls) on --rl-seeds RL seeds per SFT seed
  evaluation   every run on the eval split, open loop (one plan per scene, `--replan-every` = horizon), the
               claim's cells and SFT with --samples sampled plans per scene; constant velocity, SFT and default
               RLFT also closed loop (re-plan every eval.replan_every)

Every step is a real command (`python -m learner ...`, `python -m sim.closed_loop_eval ...`), run in
its own process and logged to runs/reproduce/logs/. RLFT runs as the demo does, `python -m learner` with
`python -m actors --n 2` as real processes over Zenoh (each cell on its own loopback port), so the grid
measures the system users run; `--rlft-mode serial` runs it on-policy in the learner process instead
(deterministic per seed, but it trains on lag-0 rollouts only and moves the policy less in the same
steps: docs/notebook.md). The run is resumable: a
finished step (its DONE marker) is skipped, an interrupted training run resumes from its newest
checkpoint. It uses a GPU when present, since every command picks CUDA where it exists. At the end it
writes runs/reproduce/report.md (imitation, planning and ablation tables, mean ± std over seeds; the claim
as paired comparisons pooled over seeds, against SFT and against both controls), results.json, and the w_o
trade-off plot.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from experiments.grid_report import update_readme, write_report
from experiments.grid import (CLAIM_CELLS, CLOSED_CELLS, CLOSED_LOOP, OPEN_LOOP_K, RLFT_VARIANTS, SFT_VARIANTS, Step,
                              eval_dir, final_checkpoint, rl_seed_value, rlft_dir, sft_dir)
from experiments.launch import free_port, loopback_args
from magnified.errors import add_debug_flag, run_command

def plan(args: argparse.Namespace) -> list[Step]:
    """Every step of the grid, in an order that respects the dependencies."""
    root = Path(args.out)
    py = [sys.executable]
    common = (["--config", args.config] if args.config else []) + [f"--set={s}" for s in args.set]
    scenes = ["--scenes", args.scenes] if args.scenes else []
    eval_scenes = ["--scenes", args.eval_scenes] if args.eval_scenes else []
    sft_eval = ["--eval-scenes", args.eval_scenes] if args.eval_scenes else []
    steps: list[Step] = []

    def evaluate(name: str, seed: int | None, policy: str, needs: tuple[str, ...], loops: tuple[str, ...],
                 rl_seed: int | None = None, samples: bool = False) -> None:
        for loop in loops:
            out = eval_dir(root, name, seed, loop, rl_seed)
            k = OPEN_LOOP_K if loop == "open" else None
            agents = ["--agents", "idm"] if loop == "closed_idm" else []
            sampled = samples and loop == "open" and args.samples > 0  # the claim's cells: sampled-plan cost too
            steps.append(Step(
                f"eval/{loop}/{out.name}",
                [*py, "-m", "sim.closed_loop_eval", "--policy", policy, "--out", str(out), *eval_scenes,
                 "--num-scenes", str(args.num_eval_scenes if loop == "open" else args.num_closed_scenes),
                 "--workers", str(args.eval_workers), *common,
                 *(["--replan-every", str(k)] if k else []), *agents,
                 *(["--samples", str(args.samples)] if sampled else [])],
                out, needs))

    closed = ("closed", "closed_idm") if CLOSED_LOOP in args.rlft_variants else ("closed",)  # IDM: for that cell
    evaluate("constant_velocity", None, "constant_velocity", (), ("open", "closed"))
    for seed in args.seeds:
        for variant, sets in SFT_VARIANTS.items():
            if variant not in args.sft_variants:
                continue
            out = sft_dir(root, variant, seed)
            steps.append(Step(
                f"sft/{out.name}",
                [*py, "-m", "learner", "--stage", "sft", "--out", str(out), *scenes, *sft_eval, *common,
                 f"--set=sft.seed={seed}", *[f"--set={s}" for s in sets]],
                out, resumable=True))
            loops = ("open", *closed) if variant == "sft" else ("open",)
            evaluate(variant, seed, f"@{out}", (f"sft/{out.name}",), loops, samples=variant == "sft")
        base = f"sft/{sft_dir(root, 'sft', seed).name}"
        for variant, sets in RLFT_VARIANTS.items():
            if variant not in args.rlft_variants:
                continue
            serial = args.rlft_mode == "serial"
            for r in range(args.rl_seeds if variant in CLAIM_CELLS else 1):
                out = rlft_dir(root, variant, seed, r)
                seeds = [f"--set=rl.seed={rl_seed_value(seed, r)}", f"--set=actor.seed={rl_seed_value(seed, r)}"]
                steps.append(Step(
                    f"rlft/{out.name}",
                    [*py, "-m", "learner", "--stage", "rlft", *(["--serial"] if serial else []),
                     "--init", f"@{sft_dir(root, 'sft', seed)}", "--out", str(out), *scenes, *common, *seeds,
                     *[f"--set={s}" for s in sets]],
                    out, (base,), resumable=True, actors=0 if serial else args.actors,
                    companion=None if serial else [*py, "-m", "actors", "--n", str(args.actors), "--run", out.name,
                                                   *scenes, *actor_sets(common), *seeds,
                                                   *actor_sets([f"--set={s}" for s in sets])]))
                loops = ("open", *closed) if variant in CLOSED_CELLS else ("open",)
                evaluate(f"rlft_{variant}", seed, f"@{out}", (f"rlft/{out.name}",), loops, rl_seed=r,
                         samples=variant in CLAIM_CELLS)
    return steps


def actor_sets(flags: list[str]) -> list[str]:
    """The flags an actor takes: reward.* settings belong to the learner, which sends them with its weights."""
    return [f for f in flags if not f.removeprefix("--set=").startswith("reward.")]


def resolve(argv: list[str]) -> list[str]:
    """`@RUN` arguments become RUN's newest checkpoint (known only once RUN has finished)."""
    return [str(final_checkpoint(Path(a[1:]))) if a.startswith("@") else a for a in argv]


class Runner:
    """Runs steps as subprocesses, up to `jobs` at a time, each with its share of the CPU threads."""

    def __init__(self, steps: list[Step], root: Path, jobs: int, dry_run: bool = False) -> None:
        self.steps, self.root, self.jobs, self.dry_run = steps, root, max(1, jobs), dry_run
        self.logs = root / "logs"
        self.times: dict[str, float] = {}
        self.companions: dict[str, subprocess.Popen] = {}  # step name -> the process beside it
        threads = max(1, (os.cpu_count() or 1) // self.jobs)
        self.env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", str(threads)),
                    "MPLBACKEND": "Agg", "PYTHONUNBUFFERED": "1"}

    def run(self) -> list[str]:
        """Run every unfinished step; returns the names of the steps that failed (their dependants are skipped)."""
        pending = [s for s in self.steps if not s.done.exists()]
        finished = {s.name for s in self.steps if s.done.exists()}
        failed: set[str] = set()
        print(f"reproduce: {len(self.steps)} steps, {len(finished)} already done, {len(pending)} to run "
              f"({self.jobs} at a time, OMP_NUM_THREADS={self.env['OMP_NUM_THREADS']})", flush=True)
        running: dict[str, tuple[subprocess.Popen, float, Step]] = {}
        t_start = time.monotonic()
        while pending or running:
            for step in list(pending):
                if len(running) >= self.jobs:
                    break
                if any(n in failed for n in step.needs):
                    pending.remove(step)
                    failed.add(step.name)
                    print(f"  skip {step.name}: a step it needs failed", flush=True)
                elif all(n in finished for n in step.needs):
                    pending.remove(step)
                    proc = self.start(step)
                    if proc is None:
                        finished.add(step.name)
                    else:
                        running[step.name] = (proc, time.monotonic(), step)
            for name, (proc, started, step) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[name]
                self.stop_companion(step)
                took = time.monotonic() - started
                if proc.returncode == 0:
                    step.done.write_text(json.dumps({"wall_s": round(took, 1),
                                                     **({"actors": step.actors} if step.actors else {})}))
                    finished.add(name)
                    status = "done"
                else:
                    failed.add(name)
                    status = f"FAILED (exit {proc.returncode}, see {self.log_path(step)})"
                done = sum(1 for s in self.steps if s.name in finished)
                print(f"  [{done}/{len(self.steps)}, {(time.monotonic() - t_start) / 60:.1f} min] {name}: {status} "
                      f"in {took / 60:.1f} min", flush=True)
            if running:
                time.sleep(0.5)
        return sorted(failed)

    def log_path(self, step: Step) -> Path:
        return self.logs / (step.name.replace("/", "__") + ".log")

    def start(self, step: Step) -> subprocess.Popen | None:
        # A dry run cannot know the checkpoints of runs it did not make: it shows them as `@RUN`.
        argv = list(step.argv) if self.dry_run else resolve(step.argv)
        if step.resumable and list((step.out / "checkpoints").glob("step_*")):
            argv.append("--resume")
        companion = list(step.companion or [])
        if companion:  # learner and actors meet on a loopback port of their own: cells may run side by side

            link = loopback_args(free_port())
            argv, companion = argv + link, companion + link
        print(f"  start {step.name}: {shlex.join(argv[1:])}", flush=True)
        if companion:
            print(f"    with {shlex.join(companion[1:])}", flush=True)
        if self.dry_run:
            return None
        self.logs.mkdir(parents=True, exist_ok=True)
        step.out.mkdir(parents=True, exist_ok=True)
        with open(self.log_path(step), "ab") as log:  # the child keeps its own copy of the handle
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self.env)
        if companion:
            with open(self.log_path(step).with_suffix(".actors.log"), "ab") as side:
                self.companions[step.name] = subprocess.Popen(companion, stdout=side, stderr=subprocess.STDOUT,
                                                              env={**self.env, "OMP_NUM_THREADS": "1"})
        return proc

    def stop_companion(self, step: Step, grace_s: float = 30.0) -> None:
        """The actors leave when their learner says stop; any still there after `grace_s` are terminated."""
        proc = self.companions.pop(step.name, None)
        if proc is None:
            return
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


# ----------------------------------------------------------------------------- CLI


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m experiments.reproduce", description=__doc__.splitlines()[0],
                                epilog="Finished steps are skipped: run the same command again to resume.")
    p.add_argument("--out", default="runs/reproduce", help="output root (default: runs/reproduce)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="seeds of every cell (default: 0 1)")
    p.add_argument("--jobs", type=int, default=1,
                   help="steps run at once, each with cpu_count/jobs threads (default: 1)")
    p.add_argument("--config", default=None, help="TOML config of every run (default: configs/default.toml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for every run, repeatable (e.g. --set rl.steps=20)")
    p.add_argument("--scenes", default=None, metavar="GLOB", help="training scenes (default: data.train_glob)")
    p.add_argument("--eval-scenes", default=None, metavar="GLOB", help="eval scenes (default: data.eval_glob)")
    p.add_argument("--num-eval-scenes", type=int, default=2000,
                   help="eval scenes per evaluation, 0 = all (default: 2000)")
    p.add_argument("--num-closed-scenes", type=int, default=500,
                   help="eval scenes per closed-loop evaluation, 0 = all (default: 500)")
    p.add_argument("--rl-seeds", type=int, default=3,
                   help="RL seeds per SFT seed of the claim's cells: RLFT at w_o = 0.5 and both controls (default: 3)")
    p.add_argument("--samples", type=int, default=4,
                   help="sampled plans per scene scored in the claim cells' open-loop evaluations (default: 4)")
    p.add_argument("--eval-workers", type=int, default=1, help="worker processes of each closed-loop evaluation")
    p.add_argument("--rlft-mode", choices=("distributed", "serial"), default="distributed",
                   help="RLFT as learner + actor processes over Zenoh, as in the demo (default), or --serial "
                        "in the learner process (see docs/notebook.md)")
    p.add_argument("--actors", type=int, default=2, help="actor processes of each distributed RLFT run (default: 2)")
    p.add_argument("--sft-variants", nargs="+", default=list(SFT_VARIANTS), choices=list(SFT_VARIANTS),
                   help="SFT cells to run (default: all)")
    p.add_argument("--rlft-variants", nargs="+", default=list(RLFT_VARIANTS), choices=list(RLFT_VARIANTS),
                   help="RLFT cells to run (default: all)")
    p.add_argument("--dry-run", action="store_true", help="print the commands of the unfinished steps and stop")
    p.add_argument("--report-only", action="store_true", help="only (re)write the report from what has finished")
    p.add_argument("--update-readme", default=None, metavar="README",
                   help="also rewrite README's generated results block from this report and --demo's")
    p.add_argument("--demo", default="runs/demo", help="demo run whose report goes into the README (default: runs/demo)")
    p.add_argument("--docs", default="docs/results", help="where the README's result images go (default: docs/results)")
    add_debug_flag(p)
    args = p.parse_args(argv)
    if "sft" not in args.sft_variants and args.rlft_variants:
        p.error("the RLFT cells start from the default SFT: keep `sft` in --sft-variants")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    root = Path(args.out)
    failed: list[str] = []
    if not args.report_only:
        failed = Runner(plan(args), root, args.jobs, args.dry_run).run()
        if args.dry_run:
            return 0

    root.mkdir(parents=True, exist_ok=True)
    report = write_report(root, args.seeds, args.rl_seeds)
    print(report.read_text())
    print(f"wrote {report}, {root / 'results.json'}")
    if args.update_readme:
        update_readme(Path(args.update_readme), root, Path(args.demo), Path(args.docs))
        print(f"updated {args.update_readme} (images in {args.docs})")
    if failed:
        print(f"error: {len(failed)} steps failed or were skipped: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
