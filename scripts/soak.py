"""Soak test: a learner and 2 actors for a while, kill -9 an actor now and then, track memory; report PASS/FAIL.

Writes OUT/report.json, OUT/report.md and OUT/rss.png: steps, rollouts, drops by reason, restarts, RSS over
time per process, and each process's RSS growth after warm-up (mean of the last 20% against the first 20%)
against the target.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from experiments.launch import child_env, free_port, loopback_args  # noqa: E402
from magnified.io.checkpoint import latest_checkpoint


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="scripts/soak.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=30.0, help="how long to train [min] (default 30)")
    p.add_argument("--kill-every", type=float, default=120.0,
                   help="kill -9 the oldest actor and start a replacement this often [s] (default 120; 0 = never)")
    p.add_argument("--config", default="configs/tiny.toml", help="config TOML (default configs/tiny.toml)")
    p.add_argument("--out", default="runs/soak", help="soak directory: scenes, runs, report (default runs/soak)")
    p.add_argument("--num-scenes", type=int, default=40, help="training scenes to generate (default 40)")
    p.add_argument("--sample-every", type=float, default=5.0, help="RSS sampling period [s] (default 5)")
    p.add_argument("--warmup", type=float, default=60.0,
                   help="seconds after a process starts before its RSS counts for growth [s] (default 60)")
    p.add_argument("--target", type=float, default=0.10,
                   help="largest allowed RSS growth after warm-up, as a fraction (default 0.10)")
    p.add_argument("--port", type=int, default=0, help="loopback Zenoh port (default: a free one)")
    return p.parse_args(argv)


@dataclass
class Soak:
    """The processes of one soak run and what was sampled from them."""

    args: argparse.Namespace
    out: Path
    port: int
    learner: subprocess.Popen | None = None
    actors: list[tuple[str, subprocess.Popen]] = field(default_factory=list)  # (name, launcher), oldest first
    started: int = 0  # actors started so far
    restarts: int = 0
    rss: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # name -> [(t [s], RSS [MiB])]
    born: dict[str, float] = field(default_factory=dict)  # name -> start time [s since t0]
    t0: float = field(default_factory=time.monotonic)

    @property
    def run_dir(self) -> Path:
        return self.out / "rlft"

    def transport(self) -> list[str]:
        return ["--config", self.args.config, *loopback_args(self.port)]

    def log(self, name: str) -> object:
        return open(self.out / "logs" / f"{name}.log", "w")

    def start_learner(self, init: Path) -> None:
        cmd = [sys.executable, "-m", "learner", "--stage", "rlft", *self.transport(), "--init", str(init),
               "--out", str(self.run_dir), "--max-steps", str(10**9), "--set", "rl.min_actors=2"]
        self.learner = subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=self.log("learner"),
                                        stderr=subprocess.STDOUT)
        self.born["learner"] = self.now()

    def start_actor(self) -> None:
        """One `python -m actors --n 1` in a process group of its own, with a seed of its own."""
        name = f"actor{self.started}"
        cmd = [sys.executable, "-m", "actors", "--n", "1", *self.transport(), "--scenes",
               str(self.out / "data" / "train" / "*"), "--set", f"actor.seed={1000 + self.started}",
               "--set", "actor.connect_timeout_s=300"]
        proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=self.log(name), stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.actors.append((name, proc))
        self.born[name] = self.born[f"{name}.launcher"] = self.now()
        self.started += 1

    def kill_oldest_actor(self) -> str:
        """kill -9 the oldest actor (its whole process group) and start a replacement; the victim's name."""
        name, proc = self.actors.pop(0)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        self.restarts += 1
        self.start_actor()
        return name

    def now(self) -> float:
        return time.monotonic() - self.t0

    def processes(self) -> dict[str, psutil.Process]:
        """name -> process: the learner, each actor and each actor's launcher."""
        found = {}
        for name, proc in [("learner", self.learner), *self.actors]:
            try:
                ps = psutil.Process(proc.pid)
                children = [c for c in ps.children() if "resource_tracker" not in " ".join(c.cmdline())]
            except psutil.Error:
                continue
            if name == "learner":
                found[name] = ps
            else:
                found[f"{name}.launcher"] = ps
                found.update({name: c for c in children[:1]})
        return found

    def sample(self) -> None:
        t = self.now()
        for name, ps in self.processes().items():
            try:
                self.rss.setdefault(name, []).append((t, ps.memory_info().rss / 2**20))
            except psutil.Error:
                pass

    def progress(self) -> dict:
        """The learner's newest line of RUN/progress.jsonl ({} before its first step)."""
        path = self.run_dir / "progress.jsonl"
        if not path.is_file():
            return {}
        text = path.read_text()
        lines = text[: text.rfind("\n") + 1].splitlines()
        return json.loads(lines[-1]) if lines else {}

    def stop_all(self) -> None:
        """SIGTERM the learner (it checkpoints and tells the actors to stop), then make sure all are gone."""
        if self.learner is not None and self.learner.poll() is None:
            self.learner.send_signal(signal.SIGTERM)
            try:
                self.learner.wait(timeout=120)
            except subprocess.TimeoutExpired:
                self.learner.kill()
        for _, proc in self.actors:
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)


def prepare(args: argparse.Namespace, out: Path) -> Path:
    """Scenes of the soak's own and a 2-step SFT checkpoint to start RLFT from; returns the checkpoint."""

    for split, n, seed in (("train", args.num_scenes, 1), ("eval", 4, 2)):
        if not (out / "data" / split).is_dir():
            subprocess.run([sys.executable, "-m", "sim.make_scenes", "--config", args.config, "--out",
                            str(out / "data" / split), "--num-scenes", str(n), "--seed", str(seed)],
                           check=True, cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL)
    if latest_checkpoint(out / "sft") is None:
        subprocess.run([sys.executable, "-m", "learner", "--stage", "sft", "--config", args.config, "--scenes",
                        str(out / "data" / "train" / "*"), "--eval-scenes", str(out / "data" / "eval" / "*"),
                        "--out", str(out / "sft"), "--max-steps", "2"],
                       check=True, cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return latest_checkpoint(out / "sft")


def rss_growth(series: list[tuple[float, float]], born: float, warmup: float) -> dict | None:
    """Mean RSS of the last 20% of the samples after warm-up against the first 20%; None with < 10 samples."""
    after = [mib for t, mib in series if t >= born + warmup]
    if len(after) < 10:
        return None
    k = max(1, len(after) // 5)
    first, last = sum(after[:k]) / k, sum(after[-k:]) / k
    return {"first_mib": round(first, 1), "last_mib": round(last, 1), "growth": round(last / first - 1, 4),
            "samples": len(after)}


def progress_line(soak: Soak) -> str:
    p = soak.progress()
    rss = ", ".join(f"{name} {series[-1][1]:.0f}" for name, series in sorted(soak.rss.items())
                    if series and series[-1][0] >= soak.now() - 2 * soak.args.sample_every)
    return (f"[soak {soak.now() / 60:5.1f} min] step {p.get('step', 0)}, rollouts {p.get('rollouts_accepted', 0)}, "
            f"dropped {p.get('dropped', {})}, rejected {p.get('rejected', {})}, restarts {soak.restarts}; "
            f"RSS MiB: {rss}")


def run(soak: Soak) -> None:
    """Train for args.minutes, killing an actor every args.kill_every s and sampling RSS."""
    args = soak.args
    end = args.minutes * 60
    next_kill = args.kill_every if args.kill_every > 0 else float("inf")
    next_print = 60.0
    while soak.now() < end:
        if soak.learner.poll() is not None:
            raise SystemExit(f"the learner exited with {soak.learner.returncode}; see {soak.out / 'logs'}")
        soak.sample()
        if soak.now() >= next_kill:
            print(f"[soak {soak.now() / 60:5.1f} min] kill -9 {soak.kill_oldest_actor()}; started "
                  f"{soak.actors[-1][0]}", flush=True)
            next_kill += args.kill_every
        if soak.now() >= next_print:
            print(progress_line(soak), flush=True)
            next_print += 60.0
        time.sleep(args.sample_every)


def report(soak: Soak) -> dict:
    p = soak.progress()
    growth = {name: rss_growth(series, soak.born.get(name, 0.0), soak.args.warmup)
              for name, series in sorted(soak.rss.items())}
    judged = {name: g for name, g in growth.items() if g is not None}
    return {"minutes": soak.args.minutes, "config": soak.args.config, "kill_every_s": soak.args.kill_every,
            "steps": p.get("step", 0), "policy_version": p.get("policy_version", 0),
            "rollouts_accepted": p.get("rollouts_accepted", 0), "rollouts_trained": p.get("rollouts_trained", 0),
            "dropped": p.get("dropped", {}), "rejected": p.get("rejected", {}), "restarts": soak.restarts,
            "rss_target_growth": soak.args.target, "rss_growth": growth,
            "rss_pass": bool(judged) and all(g["growth"] <= soak.args.target for g in judged.values()),
            "rss_mib": {name: [[round(t, 1), round(m, 1)] for t, m in series] for name, series in soak.rss.items()}}


def markdown(r: dict) -> str:
    lines = [f"# Soak: {r['minutes']:g} min on {r['config']}, kill -9 an actor every {r['kill_every_s']:g} s", "",
             f"- steps: {r['steps']} (policy version {r['policy_version']})",
             f"- rollouts accepted: {r['rollouts_accepted']}, trained on: {r['rollouts_trained']}",
             f"- dropped: {r['dropped']}; rejected by reason: {r['rejected'] or 'none'}",
             f"- actor restarts: {r['restarts']}", "",
             f"RSS growth after warm-up (last 20% vs first 20%), target <= {r['rss_target_growth']:.0%}:", "",
             "| process | first [MiB] | last [MiB] | growth | |", "|---|---|---|---|---|"]
    for name, g in r["rss_growth"].items():
        if g is None:
            lines.append(f"| {name} | | | too few samples after warm-up | |")
        else:
            verdict = "PASS" if g["growth"] <= r["rss_target_growth"] else "FAIL"
            lines.append(f"| {name} | {g['first_mib']} | {g['last_mib']} | {g['growth']:+.1%} | {verdict} |")
    lines += ["", f"**RSS: {'PASS' if r['rss_pass'] else 'FAIL'}**", "", "![RSS over time](rss.png)", ""]
    return "\n".join(lines)


def plot(r: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for name, series in sorted(r["rss_mib"].items()):
        if series:
            ax.plot([t / 60 for t, _ in series], [m for _, m in series], label=name, lw=1)
    ax.set_xlabel("time [min]")
    ax.set_ylabel("RSS [MiB]")
    ax.set_title("soak: RSS per process")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = (ROOT / args.out).resolve()
    (out / "logs").mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "rlft", ignore_errors=True)  # each soak trains from the start
    init = prepare(args, out)
    soak = Soak(args, out, args.port or free_port())
    print(f"[soak] learner + 2 actors for {args.minutes:g} min on {args.config}; logs in {out / 'logs'}", flush=True)
    try:
        soak.start_learner(init)
        soak.start_actor(), soak.start_actor()
        run(soak)
    finally:
        soak.stop_all()
    r = report(soak)
    (out / "report.json").write_text(json.dumps(r, indent=1))
    (out / "report.md").write_text(markdown(r))
    plot(r, out / "rss.png")
    print(markdown(r).split("![")[0].strip())
    print(f"[soak] wrote {out / 'report.json'}, {out / 'report.md'}, {out / 'rss.png'}")
    return 0 if r["rss_pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
