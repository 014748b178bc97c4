"""`python -m magnified.reproduce`: the paper's experiments at the embedded scale, over several seeds.

The grid (each cell once per seed):
  SFT          sft (the default), blackout (black images), no_route (prompt without the route)
  RLFT         from each seed's default SFT: w_o in {0, 0.25, 0.5, 0.75, 1}, alpha in {0, 0.1, 0.3, 0.5},
               token- vs sequence-level reward (w_o = 0.5, alpha = 0.3, token is the shared default cell)
  evaluation   every run on the eval split, open loop (one plan per scene, `--replan-every` = horizon);
               constant velocity, SFT and default RLFT also closed loop (re-plan every eval.replan_every)

Every step is a real command (`python -m learner ...`, `python -m sim.closed_loop_eval ...`), run in
its own process and logged to runs/reproduce/logs/. RLFT runs serially (`--serial`: on-policy, the
actor in the learner process) so that the grid is deterministic per seed. The run is resumable: a
finished step (its DONE marker) is skipped, an interrupted training run resumes from its newest
checkpoint. It uses a GPU when present, since every command picks CUDA where it exists. At the end it
writes runs/reproduce/report.md (imitation, planning and ablation tables, mean ± std over seeds),
results.json, and the w_o trade-off plot.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from magnified.report import IMITATION_COLUMNS, PLANNING_COLUMNS

SFT_VARIANTS: dict[str, tuple[str, ...]] = {
    "sft": (),
    "blackout": ("raster.blackout=true",),
    "no_route": ("prompt.use_route=false",),
}
SFT_LABELS = {"sft": "SFT", "blackout": "SFT, blackout images", "no_route": "SFT, without route"}
DEFAULT_RLFT = "w_o=0.5"
RLFT_VARIANTS: dict[str, tuple[str, ...]] = {
    "w_o=0": ("reward.w_o=0.0",),
    "w_o=0.25": ("reward.w_o=0.25",),
    DEFAULT_RLFT: ("reward.w_o=0.5",),
    "w_o=0.75": ("reward.w_o=0.75",),
    "w_o=1": ("reward.w_o=1.0",),
    "alpha=0": ("rl.alpha=0.0",),
    "alpha=0.1": ("rl.alpha=0.1",),
    "alpha=0.5": ("rl.alpha=0.5",),
    "sequence": ("reward.level=sequence",),
}
DEFAULT_ALPHA = "0.3"  # configs/default.toml's rl.alpha: the DEFAULT_RLFT cell is the alpha sweep's 0.3
W_O_SWEEP = ("w_o=0", "w_o=0.25", DEFAULT_RLFT, "w_o=0.75", "w_o=1")
ALPHA_SWEEP = ("alpha=0", "alpha=0.1", DEFAULT_RLFT, "alpha=0.5")
LEVEL_SWEEP = (DEFAULT_RLFT, "sequence")
ABLATION_COLUMNS = (("ade_8s", "ADE@8s [m]"), ("overlap_rate", "Overlap Rate"), ("offroad_rate", "Off-Road Rate"),
                    ("route_progress", "Route Progress"), ("parse_failure_rate", "Parse failures"))
OPEN_LOOP_K = 80  # re-plan period = the 8 s horizon at 10 Hz: the t0 plan is executed, i.e. open loop


@dataclasses.dataclass
class Step:
    """One command of the grid. `out` is its directory; `done` marks it finished; `needs` are step names."""

    name: str
    argv: list[str]
    out: Path
    needs: tuple[str, ...] = ()
    resumable: bool = False

    @property
    def done(self) -> Path:
        return self.out / "DONE"


def sft_dir(root: Path, variant: str, seed: int) -> Path:
    return root / "sft" / f"{variant}_s{seed}"


def rlft_dir(root: Path, variant: str, seed: int) -> Path:
    return root / "rlft" / f"{variant.replace('=', '')}_s{seed}"


def eval_dir(root: Path, name: str, seed: int | None, loop: str) -> Path:
    tag = name.replace("=", "").replace("/", "_")
    return root / "eval" / loop / (tag if seed is None else f"{tag}_s{seed}")


def final_checkpoint(run: Path) -> Path:
    """The newest checkpoint of a finished run (the run's last step)."""
    from magnified.checkpoint import latest_checkpoint

    ckpt = latest_checkpoint(run)
    if ckpt is None:
        raise FileNotFoundError(f"{run}: no checkpoint; was the run finished?")
    return ckpt


def plan(args: argparse.Namespace) -> list[Step]:
    """Every step of the grid, in an order that respects the dependencies."""
    root = Path(args.out)
    py = [sys.executable]
    common = (["--config", args.config] if args.config else []) + [f"--set={s}" for s in args.set]
    scenes = ["--scenes", args.scenes] if args.scenes else []
    eval_scenes = ["--scenes", args.eval_scenes] if args.eval_scenes else []
    sft_eval = ["--eval-scenes", args.eval_scenes] if args.eval_scenes else []
    steps: list[Step] = []

    def evaluate(name: str, seed: int | None, policy: str, needs: tuple[str, ...], loops: tuple[str, ...]) -> None:
        for loop in loops:
            out = eval_dir(root, name, seed, loop)
            k = OPEN_LOOP_K if loop == "open" else None
            steps.append(Step(
                f"eval/{loop}/{out.name}",
                [*py, "-m", "sim.closed_loop_eval", "--policy", policy, "--out", str(out), *eval_scenes,
                 "--num-scenes", str(args.num_eval_scenes), "--workers", str(args.eval_workers), *common,
                 *(["--replan-every", str(k)] if k else [])],
                out, needs))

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
            loops = ("open", "closed") if variant == "sft" else ("open",)
            evaluate(variant, seed, f"@{out}", (f"sft/{out.name}",), loops)
        base = f"sft/{sft_dir(root, 'sft', seed).name}"
        for variant, sets in RLFT_VARIANTS.items():
            if variant not in args.rlft_variants:
                continue
            out = rlft_dir(root, variant, seed)
            steps.append(Step(
                f"rlft/{out.name}",
                [*py, "-m", "learner", "--stage", "rlft", "--serial", "--init", f"@{sft_dir(root, 'sft', seed)}",
                 "--out", str(out), *scenes, *common, f"--set=rl.seed={seed}", f"--set=actor.seed={seed}",
                 *[f"--set={s}" for s in sets]],
                out, (base,), resumable=True))
            loops = ("open", "closed") if variant == DEFAULT_RLFT else ("open",)
            evaluate(f"rlft_{variant}", seed, f"@{out}", (f"rlft/{out.name}",), loops)
    return steps


def resolve(argv: list[str]) -> list[str]:
    """`@RUN` arguments become RUN's newest checkpoint (known only once RUN has finished)."""
    return [str(final_checkpoint(Path(a[1:]))) if a.startswith("@") else a for a in argv]


class Runner:
    """Runs steps as subprocesses, up to `jobs` at a time, each with its share of the CPU threads."""

    def __init__(self, steps: list[Step], root: Path, jobs: int, dry_run: bool = False) -> None:
        self.steps, self.root, self.jobs, self.dry_run = steps, root, max(1, jobs), dry_run
        self.logs = root / "logs"
        self.times: dict[str, float] = {}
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
                took = time.monotonic() - started
                if proc.returncode == 0:
                    step.done.write_text(json.dumps({"wall_s": round(took, 1)}))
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
        argv = resolve(step.argv)
        if step.resumable and list((step.out / "checkpoints").glob("step_*")):
            argv.append("--resume")
        print(f"  start {step.name}: {shlex.join(argv[1:])}", flush=True)
        if self.dry_run:
            return None
        self.logs.mkdir(parents=True, exist_ok=True)
        step.out.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path(step), "ab")
        return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=self.env)


# ----------------------------------------------------------------------------- report


def load(path: Path) -> dict | None:
    try:
        return json.loads((path / "metrics.json").read_text())
    except (OSError, ValueError):
        return None


def stats(values: list[float]) -> tuple[float, float] | None:
    """Mean and sample standard deviation (0 for one value) of the finite values; None if there are none."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not v:
        return None
    mean = sum(v) / len(v)
    std = math.sqrt(sum((x - mean) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return mean, std


def collect(root: Path, seeds: list[int]) -> dict:
    """{loop: {name: {metric: [value per seed]}}} from every finished evaluation under root/eval."""
    out: dict = {"open": {}, "closed": {}}
    names = (["constant_velocity"] + list(SFT_VARIANTS) + [f"rlft_{v}" for v in RLFT_VARIANTS])
    for loop in out:
        key = "open_loop" if loop == "open" else "closed_loop"
        for name in names:
            dirs = [eval_dir(root, name, None, loop)] if name == "constant_velocity" else \
                [eval_dir(root, name, s, loop) for s in seeds]
            ms = [m for m in (load(d) for d in dirs) if m is not None]
            if ms:
                out[loop][name] = {k: [m[key].get(k) for m in ms] for k in ms[0][key]}
                out[loop][name]["num_scenes"] = [m["num_scenes"] for m in ms]
    return out


def cell(values: list | None) -> str:
    s = stats(values or [])
    if s is None:
        return "—"
    return f"{s[0]:.3f}" if len(values) == 1 else f"{s[0]:.3f} ± {s[1]:.3f}"


def md_table(rows: dict[str, dict], labels: dict[str, str], columns) -> str:
    head = "| | seeds | " + " | ".join(c[1] for c in columns) + " |"
    lines = [head, "|---|---|" + "---|" * len(columns)]
    for name, label in labels.items():
        if name in rows:
            r = rows[name]
            lines.append(f"| {label} | {len(r['num_scenes'])} | " + " | ".join(cell(r.get(k)) for k, _ in columns) + " |")
    return "\n".join(lines)


def rlft_label(variant: str) -> str:
    if variant == DEFAULT_RLFT:
        return f"RLFT (w_o = 0.5, α = {DEFAULT_ALPHA}, token)"
    if variant == "sequence":
        return "RLFT, sequence-level reward"
    key, value = variant.split("=")
    return f"RLFT, {'α' if key == 'alpha' else key} = {value}"


def relative(rows: dict, a: str, b: str, key: str) -> float | None:
    sa, sb = stats(rows.get(a, {}).get(key, [])), stats(rows.get(b, {}).get(key, []))
    if sa is None or sb is None or sb[0] == 0:
        return None
    return (sa[0] - sb[0]) / abs(sb[0])


def claim_lines(data: dict) -> list[str]:
    """The paper's claim, checked on the means: RLFT (w_o=0.5) below SFT on overlap and off-road, ADE within 10%."""
    lines = []
    for loop in ("open", "closed"):
        rows = data[loop]
        if "sft" not in rows or f"rlft_{DEFAULT_RLFT}" not in rows:
            continue
        r = {k: relative(rows, f"rlft_{DEFAULT_RLFT}", "sft", k) for k in ("overlap_rate", "offroad_rate", "ade_8s")}
        if any(v is None for v in r.values()):
            continue
        holds = r["overlap_rate"] < 0 and r["offroad_rate"] < 0 and r["ade_8s"] <= 0.10
        lines.append(f"- {loop} loop: overlap rate {100 * r['overlap_rate']:+.1f}%, off-road rate "
                     f"{100 * r['offroad_rate']:+.1f}%, ADE@8s {100 * r['ade_8s']:+.1f}% → the claim "
                     f"{'holds' if holds else 'does NOT hold'}")
    return lines


def tradeoff_plot(rows: dict, path: Path) -> bool:
    """Overlap rate against off-road rate over the w_o sweep (mean ± std over seeds), SFT for reference."""
    points = [(v, rows[f"rlft_{v}"]) for v in W_O_SWEEP if f"rlft_{v}" in rows]
    if not points:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4))
    xs, ys = [], []
    for v, r in points:
        (ox, sx), (oy, sy) = stats(r["offroad_rate"]), stats(r["overlap_rate"])
        ax.errorbar(ox, oy, xerr=sx, yerr=sy, fmt="o", color="C0", capsize=3)
        ax.annotate(v, (ox, oy), textcoords="offset points", xytext=(5, 4), fontsize=8)
        xs.append(ox)
        ys.append(oy)
    ax.plot(xs, ys, color="C0", alpha=0.4, label="RLFT, w_o sweep")
    if "sft" in rows:
        (ox, sx), (oy, sy) = stats(rows["sft"]["offroad_rate"]), stats(rows["sft"]["overlap_rate"])
        ax.errorbar(ox, oy, xerr=sx, yerr=sy, fmt="s", color="C3", capsize=3, label="SFT")
    ax.set_xlabel("off-road rate")
    ax.set_ylabel("overlap rate")
    ax.set_title("w_o trade-off, open loop (mean ± std over seeds)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def run_times(root: Path) -> dict[str, float]:
    """Wall time [s] of every finished step, from its DONE marker."""
    times = {}
    for done in root.glob("**/DONE"):
        try:
            times[str(done.parent.relative_to(root))] = float(json.loads(done.read_text())["wall_s"])
        except (OSError, ValueError, KeyError):
            continue
    return times


def write_report(root: Path, seeds: list[int]) -> Path:
    data = collect(root, seeds)
    opened, closed = data["open"], data["closed"]
    n = next((r["num_scenes"][0] for r in opened.values()), 0)
    times = run_times(root)
    out = ["# MAGNIFIED: the paper's experiments at the embedded scale", "",
           f"`python -m magnified.reproduce`, seeds {', '.join(map(str, seeds))}; every number is the mean ± "
           f"standard deviation over seeds, on {n} eval scenes. Open loop executes the t=0 plan; closed loop "
           "re-plans every 0.5 s. Total compute: "
           f"{sum(times.values()) / 60:.0f} min over {len(times)} steps.", ""]
    imitation_labels = {"constant_velocity": "constant velocity", **SFT_LABELS, f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
    out += ["## Imitation (open loop)", "", md_table(opened, imitation_labels, IMITATION_COLUMNS), ""]
    planning_labels = {"constant_velocity": "constant velocity", "sft": "SFT", f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
    for loop, rows in (("open", opened), ("closed", closed)):
        out += [f"## Planning ({loop} loop)", "", md_table(rows, planning_labels, PLANNING_COLUMNS), ""]
    out += ["## The claim: RLFT (w_o = 0.5) against SFT", ""] + (claim_lines(data) or ["- not evaluated yet"]) + [""]
    for title, sweep in (("w_o trade-off", W_O_SWEEP), ("KL weight α", ALPHA_SWEEP),
                         ("token- vs sequence-level reward", LEVEL_SWEEP)):
        labels = {"sft": "SFT", **{f"rlft_{v}": rlft_label(v) for v in sweep}}
        out += [f"## Ablation: {title} (open loop)", "", md_table(opened, labels, ABLATION_COLUMNS), ""]
    if tradeoff_plot(opened, root / "wo_tradeoff.png"):
        out += ["![w_o trade-off](wo_tradeoff.png)", ""]
    report = root / "report.md"
    report.write_text("\n".join(out))
    (root / "results.json").write_text(json.dumps({"seeds": seeds, "metrics": data, "wall_s": times}, indent=1))
    return report


# ----------------------------------------------------------------------------- README


README_BEGIN = "<!-- results:begin (written by `python -m magnified.reproduce --update-readme`; do not edit by hand) -->"
README_END = "<!-- results:end -->"


def report_body(report: Path, image_dir: Path, prefix: str, docs_link: str) -> list[str]:
    """A report's lines under a README heading of level 3: its title dropped, headings two levels down,
    and its images copied to image_dir as prefix_NAME (linked as docs_link/prefix_NAME)."""
    import re
    import shutil

    lines = []
    for line in report.read_text().splitlines():
        if line.startswith("# "):
            continue
        if line.startswith("#"):
            line = "##" + line
        for name in re.findall(r"\]\(([^)/]+\.png)\)", line):
            shutil.copyfile(report.parent / name, image_dir / f"{prefix}_{name}")
            line = line.replace(f"]({name})", f"]({docs_link}/{prefix}_{name})")
        lines.append(line)
    return lines


def video_frame(videos: Path, out: Path, at: float = 0.6) -> bool:
    """The frame `at` of the way through the first MP4 under videos/, saved as a PNG."""
    import cv2

    for mp4 in sorted(videos.glob("*.mp4")):
        cap = cv2.VideoCapture(str(mp4))
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.set(cv2.CAP_PROP_POS_FRAMES, max(0, int(n * at)))
        ok, frame = cap.read()
        cap.release()
        if ok:
            return bool(cv2.imwrite(str(out), frame))
    return False


def update_readme(readme: Path, reproduce_root: Path, demo_root: Path, docs: Path) -> None:
    """Rewrite the README's generated results block from runs/reproduce/report.md and runs/demo/report.md."""
    docs.mkdir(parents=True, exist_ok=True)
    link = docs.relative_to(readme.parent).as_posix() if docs.is_relative_to(readme.parent) else str(docs)
    block = [README_BEGIN, ""]
    demo = demo_root / "report.md"
    if demo.exists():
        block += ["### The demo (`bash scripts/demo.sh`)", ""] + report_body(demo, docs, "demo", link) + [""]
        frame = docs / "closed_loop_rlft.png"
        if video_frame(demo_root / "eval" / "rlft" / "videos", frame):
            block += ["A closed-loop rollout of the RLFT policy (frame of "
                      f"`{demo_root}/eval/rlft/videos/*.mp4`):", "", f"![closed-loop RLFT]({link}/{frame.name})", ""]
    rep = reproduce_root / "report.md"
    if rep.exists():
        block += ["### The experiments (`python -m magnified.reproduce`)", ""] + \
            report_body(rep, docs, "reproduce", link) + [""]
    block.append(README_END)
    text = readme.read_text()
    if README_BEGIN in text and README_END in text:
        head, rest = text.split(README_BEGIN, 1)
        tail = rest.split(README_END, 1)[1]
    else:
        raise SystemExit(f"error: {readme} has no results block: add the lines\n{README_BEGIN}\n{README_END}")
    readme.write_text(head + "\n".join(block) + tail)


# ----------------------------------------------------------------------------- CLI


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m magnified.reproduce", description=__doc__.splitlines()[0],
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
    p.add_argument("--num-eval-scenes", type=int, default=500, help="eval scenes per evaluation, 0 = all (default: 500)")
    p.add_argument("--eval-workers", type=int, default=1, help="worker processes of each closed-loop evaluation")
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
    report = write_report(root, args.seeds)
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
    raise SystemExit(main())
