"""Benchmark: distributed RLFT rollouts/s into the learner with 2 actor processes vs 1, and the learner step's time
split; --learner-only: the learner on a fixed batch by rl.freeze; --actor-modes: one actor's rollouts/s closed loop
(unbranched and branching) against open loop."""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from magnified.io.checkpoint import latest_checkpoint  # noqa: E402
from magnified.policy.loading import load_checkpoint
from magnified.config import load_config  # noqa: E402
from experiments.launch import child_env as launch_env, free_port, loopback_args  # noqa: E402
from magnified.io.archive import iter_archive
from magnified.rl.batch import rollouts_to_batch
from magnified.rl.update import RLFTLearner, frozen_copy, reset_value_head
from magnified.config import rlft_config
from magnified.policy.planner import ModelPlanner
from magnified.rl.rewards import Reward
from magnified.rl.scoring import collect_rollouts
from sim.rollouts import collect
from sim.scenes.womd import SceneDataset

TINY = ROOT / "configs" / "tiny.toml"
DEFAULT_SCENES = ROOT / "data" / "synthetic" / "train"
ACTOR_STATUS = re.compile(r"(actor\d+-\d+): (\d+) rollouts \(([\d.]+)/s\)")


def child_env() -> dict:
    return launch_env("1")


transport_args = loopback_args


def run_checked(cmd: list[str], what: str) -> None:
    done = subprocess.run(cmd, env=child_env(), cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{what} failed ({done.returncode}):\n{(done.stdout + done.stderr)[-3000:]}")


def tiny_checkpoint(tmp: Path) -> tuple[Path, str]:
    """Tiny scenes and a 2-step tiny SFT checkpoint, for a machine with no runs/sft yet."""
    py = sys.executable
    print("no checkpoint under runs/sft: building a tiny one with configs/tiny.toml", flush=True)
    run_checked([py, "-m", "sim.make_scenes", "--config", str(TINY), "--out", str(tmp / "scenes"),
                 "--num-scenes", "12"], "sim.make_scenes")
    scenes = str(tmp / "scenes" / "*")
    run_checked([py, "-m", "learner", "--stage", "sft", "--config", str(TINY), "--scenes", scenes,
                 "--eval-scenes", scenes, "--out", str(tmp / "sft"), "--max-steps", "2"], "learner --stage sft")
    return latest_checkpoint(tmp / "sft"), scenes


def scalars(tb_dir: Path, tag: str) -> list:
    """ScalarEvents (wall_time, step, value) of one TensorBoard tag, in step order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir), size_guidance={"scalars": 0, "histograms": 1, "tensors": 1})
    acc.Reload()
    return sorted(acc.Scalars(tag), key=lambda e: e.step) if tag in acc.Tags()["scalars"] else []


def stop_tree(proc: subprocess.Popen) -> None:
    """Kill a launcher that did not exit by itself, with the processes it started (ours, by pid)."""
    if proc.poll() is not None:
        return
    import psutil

    for child in psutil.Process(proc.pid).children(recursive=True):
        child.kill()
    proc.kill()
    proc.communicate()


def distributed_run(config: str, ckpt: Path, scenes: str, n_actors: int, steps: int, warmup: int,
                    tmp: Path, timeout_s: float, learner_set: tuple = (), learner_env: dict | None = None) -> dict:
    """One learner + `n_actors` actor processes over loopback Zenoh until the learner's --max-steps
    (learner_set: its --set overrides; learner_env: its environment, default child_env())."""

    port, out = free_port(), tmp / f"rlft_{n_actors}actor"
    out.parent.mkdir(parents=True, exist_ok=True)
    actors_log_path = out.parent / f"actors_{n_actors}.log"
    py = sys.executable
    learner_cmd = [py, "-m", "learner", "--stage", "rlft", "--config", config, *transport_args(port),
                   "--init", str(ckpt), "--out", str(out), "--max-steps", str(steps),
                   *(a for kv in learner_set for a in ("--set", kv))]
    actors_cmd = [py, "-m", "actors", "--n", str(n_actors), "--config", config, *transport_args(port),
                  "--scenes", scenes, "--run", out.name]
    started = time.monotonic()
    learner = subprocess.Popen(learner_cmd, env=learner_env or child_env(), cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    serving = threading.Event()

    def read_learner() -> None:
        for line in learner.stdout:
            lines.append(line)
            if "serving weights" in line:
                serving.set()

    reader = threading.Thread(target=read_learner, daemon=True)
    reader.start()
    actors = None
    try:
        # The actors start once the learner serves its first weights, so neither count's window holds
        # refused early pulls ("the learner has no weights yet") and the actors' 1 s retry waits.
        while not serving.wait(0.2):
            if learner.poll() is not None or time.monotonic() - started > timeout_s:
                reader.join(5)
                sys.exit(f"the learner never served weights (rc {learner.poll()}):\n{''.join(lines)[-3000:]}")
        with open(actors_log_path, "w") as sink:  # a file, so a long run never fills a pipe
            actors = subprocess.Popen(actors_cmd, env=child_env(), cwd=ROOT, stdout=sink, stderr=subprocess.STDOUT)
        learner.wait(timeout=max(1.0, timeout_s - (time.monotonic() - started)))
        reader.join(10)
        actors.wait(timeout=60)  # they exit on the learner's stop flag
    except subprocess.TimeoutExpired:
        sys.exit(f"{n_actors}-actor run did not finish in {timeout_s:.0f} s:\n{''.join(lines)[-3000:]}")
    finally:
        stop_tree(learner)
        if actors is not None:
            stop_tree(actors)
    wall = time.monotonic() - started
    learner_log = "".join(lines)
    actors_log = actors_log_path.read_text(errors="replace")
    if learner.returncode != 0:
        sys.exit(f"learner failed ({learner.returncode}):\n{learner_log[-3000:]}\nactors:\n{actors_log[-2000:]}")

    # Steady state: the learner's step-completion times (TensorBoard wall times) after `warmup` steps.
    # Each step trains on exactly rl.batch_size rollouts, so trained rollouts/s = B * steps / seconds.
    events = scalars(out / "tb", "intake/rollouts_per_s")
    stale = {e.step: e.value for e in scalars(out / "tb", "intake/dropped_stale")}
    if len(events) <= warmup + 1:
        sys.exit(f"{n_actors}-actor run logged {len(events)} steps; need more than warmup + 1 = {warmup + 1}")
    rollouts = list(iter_archive(out / "rollouts"))
    batch = len(rollouts) // len(events)
    # The window opens once every actor has delivered (steps are 1-based; rollout i was trained at i // B + 1).
    joined: dict[str, int] = {}
    for i, r in enumerate(rollouts):
        joined.setdefault(r.actor_id, i // batch + 1)
    if len(joined) < n_actors:
        sys.exit(f"only {len(joined)} of {n_actors} actors reached the learner in {len(events)} steps; raise --steps")
    start = max(warmup + 1, max(joined.values()))
    if start >= events[-1].step:
        sys.exit(f"the last actor joined at step {start} of {events[-1].step}; raise --steps")
    first, last = next(e for e in events if e.step == start), events[-1]
    seconds = last.wall_time - first.wall_time
    trained = batch * (last.step - first.step)
    dropped = stale.get(last.step, 0.0) - stale.get(first.step, 0.0)
    created = sorted(r.created_unix_ns for r in rollouts[start * batch:])
    per_actor: dict[str, int] = {}
    for r in rollouts:
        per_actor[r.actor_id] = per_actor.get(r.actor_id, 0) + 1
    produced = {m.group(1): float(m.group(3)) for m in ACTOR_STATUS.finditer(actors_log)}  # last line per actor
    return {
        "actors": n_actors, "steps": len(events), "start": start, "batch": batch, "wall_s": wall,
        "window_s": seconds,
        "rollouts_per_s": trained / seconds,
        "received_per_s": (trained + dropped) / seconds,  # + the rollouts dropped as too stale
        "created_span_per_s": (len(created) - 1) / max((created[-1] - created[0]) / 1e9, 1e-9),
        "dropped_stale": int(stale.get(last.step, 0.0)), "per_actor": per_actor,
        "actor_reported_per_s": produced,
        "versions": (min(r.policy_version for r in rollouts), max(r.policy_version for r in rollouts)),
    }


def fixed_batch(config: str, ckpt: Path, scenes: str):
    """(policy, reference, cfg, batch, seconds to sample it): a batch of rl.batch_size rollouts sampled
    in-process from the checkpoint, as the learner process would receive it."""
    loaded = load_checkpoint(ckpt)  # on the device the learner picks (CUDA, else CPU)
    policy, tokenizer, ckpt_cfg = loaded.policy, loaded.tokenizer, loaded.cfg
    cfg = rlft_config(ckpt_cfg, load_config(config))  # as the learner process builds it
    reset_value_head(policy)
    reference = frozen_copy(load_checkpoint(ckpt, device=policy.device).policy)
    b, per_scene = cfg.rl.batch_size, cfg.actor.samples_per_scene
    dataset = SceneDataset(scenes)
    picks = [i % len(dataset) for i in range(math.ceil(b / per_scene))]
    planner = ModelPlanner(policy, tokenizer, cfg)
    t = time.perf_counter()
    rollouts = collect_rollouts(planner, Reward(cfg.reward), [dataset[i] for i in picks],
                                samples_per_scene=per_scene, run="bench", actor_id="bench-0", policy_version=0,
                                seed=0, generator=torch.Generator().manual_seed(0))[:b]
    sample_s = time.perf_counter() - t
    return policy, reference, cfg, rollouts_to_batch(rollouts, tokenizer.pad_id), sample_s


class UnsharedLearner(RLFTLearner):
    """The learner before the shared pass: the reference runs its whole forward (encoder, grammar) on its own."""

    def reference_pass(self, batch, warming):
        with torch.no_grad():
            return {}, self.reference(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions).logits


def learner_rates(config: str, ckpt: Path, scenes: str, steps: int, trials: int) -> dict:
    """Seconds per RLFTLearner.step on one fixed batch (no transport, no sampling) for each setting, `steps`
    steps per trial, trials in alternating order (ABBA); rl.diagnostics_every = 0 but in the last setting (1)."""
    policy, reference, cfg, batch, _ = fixed_batch(config, ckpt, scenes)
    settings = {"unshared": (UnsharedLearner, "none", 0), "none": (RLFTLearner, "none", 0),
                "vision": (RLFTLearner, "vision", 0), "encoder": (RLFTLearner, "encoder", 0),
                "encoder+diagnostics": (RLFTLearner, "encoder", 1)}
    learners = {}
    for name, (cls, freeze, every) in settings.items():
        c = dataclasses.replace(cfg, rl=dataclasses.replace(cfg.rl, freeze=freeze, diagnostics_every=every))
        learners[name] = cls(copy.deepcopy(policy), reference, c)
        learners[name].step(batch)  # warm-up
    times: dict[str, list[float]] = {name: [] for name in settings}
    for trial in range(trials):
        for name in (list(settings) if trial % 2 == 0 else list(settings)[::-1]):
            t = time.perf_counter()
            for _ in range(steps):
                learners[name].step(batch)
            times[name].append((time.perf_counter() - t) / steps)
    step_s = {name: statistics.median(v) for name, v in times.items()}
    return {"batch": len(batch.group), "step_s": step_s, "times": times,
            "rollouts_per_s": {name: len(batch.group) / v for name, v in step_s.items()}}


def time_split(config: str, ckpt: Path, scenes: str, steps: int) -> dict:
    """Mean time per phase of RLFTLearner.step at rl.batch_size, on rollouts sampled in-process."""
    policy, reference, cfg, batch, sample_s = fixed_batch(config, ckpt, scenes)
    b = len(batch.group)
    learner = RLFTLearner(policy, reference, cfg)
    learner.step(batch)  # warm-up
    phases = ("time_reference_s", "time_forward_s", "time_loss_s", "time_backward_s")
    rows, totals = [], []
    for _ in range(steps):
        t = time.perf_counter()
        stats = learner.step(batch)
        totals.append(time.perf_counter() - t)
        rows.append([stats[p] for p in phases])
    mean = {p: statistics.mean(r[i] for r in rows) for i, p in enumerate(phases)}
    return {"batch": b, "output_tokens": int(batch.mask.sum()), "prompt_tokens": int(batch.prompt_mask.sum()),
            "params_m": sum(p.numel() for p in policy.parameters()) / 1e6, "sample_s": sample_s,
            "device": str(policy.device),
            "step_s": statistics.mean(totals), **mean}


def actor_rates(config: str, ckpt: Path, scenes: str, num_scenes: int, trials: int, variants: str,
                overrides: list[str]) -> dict:
    """Rollouts/s one actor makes in-process from `num_scenes` scenes, in alternating order; medians.

    variants "modes": open loop (one plan per sample) against closed loop (a plan per sample and re-plan, and
    the simulation), unbranched and with actor.branching. "groups": actor.samples_per_scene plans per scene
    from one encoding of it, against the same plans from that many copies of the scene (each rasterised and
    encoded)."""
    loaded = load_checkpoint(ckpt)
    cfg = rlft_config(loaded.cfg, load_config(config, overrides))
    planner, reward = ModelPlanner(loaded.policy, loaded.tokenizer, cfg), Reward(cfg.reward)
    dataset = SceneDataset(scenes)
    picks = [dataset[i % len(dataset)] for i in range(num_scenes)]
    k = cfg.actor.samples_per_scene
    ids = dict(run="bench", actor_id="bench-0", policy_version=0)

    def mode(name, branching=False):
        c = dataclasses.replace(cfg, actor=dataclasses.replace(cfg.actor, mode=name, branching=branching))
        return lambda trial: collect(planner, reward, picks, c, **ids, seed=trial,
                                     generator=torch.Generator().manual_seed(trial))

    def group(shared):
        return lambda trial: collect_rollouts(
            planner, reward, picks if shared else [s for s in picks for _ in range(k)], samples_per_scene=k if shared
            else 1, **ids, seed=trial, generator=torch.Generator().manual_seed(trial))

    runs = ({"open_loop": mode("open_loop"), "closed_loop": mode("closed_loop"),
             "branching": mode("closed_loop", True)} if variants == "modes"
            else {"copies": group(False), "shared": group(True)})
    rates: dict[str, list[float]] = {name: [] for name in runs}
    next(iter(runs.values()))(0)  # warm-up
    for trial in range(trials):
        for name in (list(runs) if trial % 2 == 0 else list(runs)[::-1]):
            t = time.perf_counter()
            made = runs[name](trial)
            rates[name].append(len(made) / (time.perf_counter() - t))
    return {name: statistics.median(r) for name, r in rates.items()} | {"trials": rates, "k": k}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default="configs/default.toml", help="learner/actor config (rl, actor sections)")
    p.add_argument("--ckpt", default=None, help="SFT checkpoint (default: newest under runs/sft, else a tiny one)")
    p.add_argument("--scenes", default=None, help="scene glob (default: data/synthetic/train/* if present)")
    p.add_argument("--steps", type=int, default=10, help="learner steps per distributed run")
    p.add_argument("--warmup", type=int, default=2, help="first learner steps left out of the rate (and any before the last actor joined)")
    p.add_argument("--split-steps", type=int, default=10, help="timed in-process learner steps")
    p.add_argument("--trials", type=int, default=2, help="runs per actor count, in ABBA order; the median is reported")
    p.add_argument("--timeout", type=float, default=300.0, help="[s] per distributed run")
    p.add_argument("--learner-only", action="store_true", help="only the learner's rollouts/s by rl.freeze (no actors)")
    p.add_argument("--learner-steps", type=int, default=3, help="learner steps per setting and trial (fixed batch)")
    p.add_argument("--learner-trials", type=int, default=4, help="trials per setting, in alternating order; median")
    p.add_argument("--actor-modes", action="store_true",
                   help="only one actor's rollouts/s, closed loop (unbranched, branching) against open loop")
    p.add_argument("--actor-groups", action="store_true",
                   help="only one actor's rollouts/s, K = actor.samples_per_scene plans from one encoding per scene "
                        "against K copies of each scene")
    p.add_argument("--actor-scenes", type=int, default=8, help="scenes per actor batch for --actor-modes/--actor-groups")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for --actor-modes/--actor-groups, e.g. actor.samples_per_scene=4 (repeatable)")
    args = p.parse_args()
    torch.set_num_threads(1)  # as OMP_NUM_THREADS=1 in the learner process
    config = str(Path(args.config).resolve())
    with tempfile.TemporaryDirectory(prefix="bench_rlft_") as d:
        tmp = Path(d)
        ckpt, scenes = (Path(args.ckpt) if args.ckpt else latest_checkpoint(ROOT / "runs" / "sft")), None
        if ckpt is None:
            ckpt, scenes = tiny_checkpoint(tmp)
        elif not (ckpt / "state.json").is_file():
            sys.exit(f"--ckpt {ckpt}: not a checkpoint directory (no state.json)")
        if args.scenes:
            scenes = args.scenes
        elif DEFAULT_SCENES.is_dir() and any(DEFAULT_SCENES.iterdir()):
            scenes = str(DEFAULT_SCENES / "*")
        elif scenes is None:
            sys.exit(f"no scenes: pass --scenes, or make {DEFAULT_SCENES} with `python -m sim.make_scenes`")
        print(f"checkpoint {ckpt}; scenes {scenes}; config {args.config}; {os.cpu_count()} CPUs", flush=True)

        if args.actor_groups or args.actor_modes:
            a = actor_rates(config, ckpt, scenes, args.actor_scenes, args.learner_trials,
                            "groups" if args.actor_groups else "modes", args.set)
            base, other = ("copies", "shared") if args.actor_groups else ("open_loop", "closed_loop")
            print(f"one actor, {args.actor_scenes} scenes x {a['k']} plans a batch ({args.learner_trials} trials, "
                  f"median; load {os.getloadavg()[0]:.1f}): " + ", ".join(
                      f"{name} {v:.2f} rollouts/s" for name, v in a.items() if name not in ("trials", "k"))
                  + f" (trials {a['trials']})")
            print(json.dumps({"name": "actor_rollouts_per_s_" + ("shared_prefix" if args.actor_groups else "closed_loop"),
                              "value": round(a[other], 3), "unit": "rollouts/s",
                              "baseline": f"{a['k']} copies of each scene, same run" if args.actor_groups
                              else "open-loop actor, same scenes and checkpoint",
                              "baseline_value": round(a[base], 3), "ratio": round(a[other] / a[base], 3)}))
            return
        rates = learner_rates(config, ckpt, scenes, args.learner_steps, args.learner_trials)
        base = rates["step_s"]["unshared"]
        print(f"learner on one fixed batch of {rates['batch']} ({args.learner_steps} steps x {args.learner_trials} "
              f"trials, median; load {os.getloadavg()[0]:.1f}):", flush=True)
        for name, step_s in rates["step_s"].items():
            label = {"unshared": "freeze none, no shared pass (before)",
                     "encoder+diagnostics": "rl.freeze = encoder, diagnostics_every 1"}.get(name, f"rl.freeze = {name}")
            print(f"  {label:38s} {step_s:7.3f} s/step  {rates['rollouts_per_s'][name]:7.2f} rollouts/s  "
                  f"{base / step_s:5.2f}x  (trials {', '.join(f'{t:.3f}' for t in rates['times'][name])})")
        best = {name: min(t) for name, t in rates["times"].items()}
        print(f"  freeze encoder vs before: {base / rates['step_s']['encoder']:.2f}x (medians), "
              f"{best['unshared'] / best['encoder']:.2f}x (best trials); freeze none vs before: "
              f"{base / rates['step_s']['none']:.2f}x, {best['unshared'] / best['none']:.2f}x", flush=True)
        if args.learner_only:
            enc = rates["rollouts_per_s"]["encoder"]
            print(json.dumps({"name": "rlft_learner_rollouts_per_s_freeze_encoder", "value": round(enc, 3),
                              "unit": "rollouts/s", "baseline": "rl.freeze = none before the shared pass, same run",
                              "baseline_value": round(rates["rollouts_per_s"]["unshared"], 3),
                              "ratio": round(base / rates["step_s"]["encoder"], 3)}))
            return

        runs: dict[int, list[dict]] = {1: [], 2: []}
        for trial in range(args.trials):
            for k in ((1, 2) if trial % 2 == 0 else (2, 1)):  # ABBA order: drift in the machine's load cancels
                load = os.getloadavg()[0]
                r = distributed_run(config, ckpt, scenes, k, args.steps, args.warmup, tmp / f"t{trial}", args.timeout)
                runs[k].append(r)
                print(f"trial {trial}, {k} actor(s): {r['rollouts_per_s']:.2f} rollouts/s trained (steps "
                      f"{r['start']}..{r['steps']}, batch {r['batch']}, {r['window_s']:.1f} s), "
                      f"{r['received_per_s']:.2f}/s incl. {r['dropped_stale']} stale-dropped; created-span "
                      f"{r['created_span_per_s']:.2f}/s; actor logs {sum(r['actor_reported_per_s'].values()):.2f}/s; "
                      f"per actor {r['per_actor']}; versions {r['versions'][0]}..{r['versions'][1]}; "
                      f"whole run {r['wall_s']:.0f} s; load {load:.1f} -> {os.getloadavg()[0]:.1f}", flush=True)

        s = time_split(config, ckpt, scenes, args.split_steps)
        names = {"time_reference_s": "reference (frozen pi_ref forward)", "time_forward_s": "policy forward + value head",
                 "time_loss_s": "loss (PG + KL + value)", "time_backward_s": "backward + clip + AdamW step"}
        print(f"learner step, batch {s['batch']} ({s['prompt_tokens']} prompt + {s['output_tokens']} output tokens, "
              f"{s['params_m']:.2f} M params, {s['device']}, 1 thread): {s['step_s']:.3f} s/step "
              f"(-> at most {s['batch'] / s['step_s']:.1f} rollouts/s); sampling the batch took {s['sample_s']:.2f} s")
        for key, label in names.items():
            print(f"  {label:36s} {s[key] * 1e3:8.1f} ms  {s[key] / s['step_s']:6.1%}")

    one, two = (statistics.median(r["rollouts_per_s"] for r in runs[k]) for k in (1, 2))
    print(f"median of {args.trials} trial(s): 1 actor {one:.2f} rollouts/s, 2 actors {two:.2f} rollouts/s, "
          f"ratio {two / one:.3f}")
    print(json.dumps({"name": "rlft_rollouts_per_s_2_actors", "value": round(two, 3), "unit": "rollouts/s",
                      "baseline": "1 actor process, same learner and config", "baseline_value": round(one, 3),
                      "ratio": round(two / one, 3)}))


if __name__ == "__main__":
    main()
