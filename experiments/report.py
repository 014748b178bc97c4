"""Markdown reports from closed_loop_eval outputs: the paper's planning table, plots, timings."""
from __future__ import annotations

import argparse
import sys
import json
import math
from pathlib import Path

from experiments.claims import comparison_line, sampled_line
from sim.compare import VERDICT_MAX_ADE_RELATIVE, VERDICT_MAX_P, compare_dirs, write_outputs
from magnified.errors import add_debug_flag, run_command
from magnified.rl.trend import TREND_PREFACE, run_trend, trend_line

PLANNING_COLUMNS = (("ade_8s", "ADE@8s [m]"), ("overlap_rate", "Overlap Rate"), ("overlap_count", "Overlap Count"),
                    ("offroad_rate", "Off-Road Rate"), ("route_progress", "Route Progress"))
IMITATION_COLUMNS = (("ade_3s", "ADE@3s"), ("ade_5s", "ADE@5s"), ("ade_8s", "ADE@8s"), ("fde_3s", "FDE@3s"),
                     ("fde_5s", "FDE@5s"), ("fde_8s", "FDE@8s"), ("parse_failure_rate", "Parse failures"))


def load_metrics(eval_dir: str | Path) -> dict:
    return json.loads((Path(eval_dir) / "metrics.json").read_text())


def decoding(metrics: dict) -> str:
    """How the evaluated plans were decoded, from a metrics.json's config."""
    cfg = metrics.get("config", {})
    e = cfg.get("eval", {})
    if not e.get("greedy", True):
        return f"sampled at temperature {cfg.get('rl', {}).get('temperature', 1.0)}"
    return "median decoding" if e.get("median", False) else "greedy (argmax) decoding"


def replan_period(metrics: dict) -> str:
    """The closed loop's re-plan period, from a metrics.json's config: e.g. "1 s" for K = 10 at 10 Hz."""
    cfg = metrics.get("config", {})
    k = cfg.get("eval", {}).get("replan_every", 5)
    hz = cfg.get("trajectory", {}).get("sim_hz", 10.0)
    return f"{k / hz:g} s"


def fmt(v, spread=None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    text = f"{v:.3f}"
    return text if spread is None else f"{text} ± {spread:.3f}"


def table(rows: dict[str, dict], loop: str, columns=PLANNING_COLUMNS) -> str:
    """A markdown table: one row per method of `rows` {name: metrics.json}, `loop` open_loop | closed_loop."""
    head = "| method | " + " | ".join(c[1] for c in columns) + " |"
    sep = "|---|" + "---|" * len(columns)
    lines = [head, sep]
    for name, m in rows.items():
        lines.append(f"| {name} | " + " | ".join(fmt(m[loop].get(k)) for k, _ in columns) + " |")
    return "\n".join(lines)


def planning_plot(rows: dict[str, dict], path: Path) -> None:
    """Grouped bars of the planning metrics, open vs closed loop, one group per metric."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    keys = [k for k, _ in PLANNING_COLUMNS]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3.2))
    names = list(rows)
    x = np.arange(len(names))
    for ax, (key, label) in zip(axes, PLANNING_COLUMNS):
        for j, loop in enumerate(("open_loop", "closed_loop")):
            vals = [rows[n][loop].get(key) or 0.0 for n in names]
            ax.bar(x + (j - 0.5) * 0.38, vals, 0.38, label=loop.replace("_", " "))
        ax.set_xticks(x, names, rotation=20)
        ax.set_title(label, fontsize=10)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def divergence_plot(rows: dict[str, dict], path: Path) -> None:
    """Closed-loop L2 to the log over time (solid) against the t0 plan's open-loop error (dashed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, (name, m) in enumerate(rows.items()):
        c = m["compounding"]
        closed = np.array([np.nan if v is None else v for v in c["log_divergence_by_time"]], float)
        opened = np.array([np.nan if v is None else v for v in c["open_loop_error_by_time"]], float)
        t = 0.1 * (np.arange(len(closed)) + 1)
        color = f"C{i}"
        ax.plot(t, closed, color=color, label=f"{name} closed loop")
        ax.plot(t, opened, color=color, ls="--", label=f"{name} open loop")
    ax.set_xlabel("time after t0 [s]")
    ax.set_ylabel("L2 to the log [m]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


DEMO_LABELS = {"constant_velocity": "constant velocity", "sft": "SFT", "rlft": "RLFT",
               "control": "RLFT, shuffled reward (control)", "sft_slowed": "SFT driven as far as RLFT (control)"}
# (what, base, other): each judged paired on the same scenes; the controls are the fairer nulls (docs/design.md,
# Claims): the shuffled reward, and SFT's own plans driven as far as RLFT's (eval.progress_scale)
DEMO_CLAIMS = (("RLFT vs SFT", "sft", "rlft"), ("RLFT vs the shuffled-reward control", "control", "rlft"),
               ("the control vs SFT", "sft", "control"), ("RLFT vs SFT driven as far", "sft_slowed", "rlft"))


def demo_dirs(demo_dir: Path, loop: str) -> dict[str, Path]:
    """{policy: eval dir} of one loop ("open" | "closed") that has a metrics.json, in DEMO_LABELS order."""
    return {k: demo_dir / "eval" / loop / k for k in DEMO_LABELS
            if (demo_dir / "eval" / loop / k / "metrics.json").exists()}


def claim_section(demo_dir: Path) -> list[str]:
    """The paired comparisons of DEMO_CLAIMS, open loop (with the verdict) and closed loop; each also written as
    compare.json / compare.md under eval/<loop>/<other>/vs_<base>/, the numbers `python -m sim.compare` prints."""
    lines = []
    for what, base, other in DEMO_CLAIMS:
        for loop, section in (("open", "open_loop"), ("closed", "closed_loop")):
            dirs = demo_dirs(demo_dir, loop)
            if base not in dirs or other not in dirs:
                continue
            c = compare_dirs(dirs[base], dirs[other])
            write_outputs(c, dirs[other] / f"vs_{base}")
            lines.append(comparison_line(what, c, section))
            if loop == "open" and (s := sampled_line(what, c)):
                lines.append(s)
    return lines


def demo_report(demo_dir: Path, elapsed_s: float | None) -> Path:
    """runs/demo/report.md from runs/demo/eval/{open,closed}/<policy>/ (metrics.json, per_scene.jsonl)."""
    loops = {loop: {DEMO_LABELS[k]: load_metrics(d) for k, d in demo_dirs(demo_dir, loop).items()}
             for loop in ("open", "closed")}
    opened, closed = loops["open"], loops["closed"]
    n_open = next(iter(opened.values()))["num_scenes"] if opened else 0
    n_closed = next(iter(closed.values()))["num_scenes"] if closed else 0
    how = f", {decoding(opened['SFT'])}" if "SFT" in opened else ""
    every = f" re-planning every {replan_period(closed['SFT'])}" if "SFT" in closed else ""
    out = ["# MAGNIFIED demo report", "",
           f"Embedded default: synthetic WOMD-format scenes, built-in vision-language planner{how}; "
           f"{n_open:,} eval scenes open loop, {n_closed:,} closed loop{every}. Every comparison is paired on the same "
           "scenes (`python -m sim.compare`): rates with exact McNemar p-values and delta-method intervals, ADE@8s "
           "with a paired bootstrap interval.", ""]
    if elapsed_s is not None:
        out += [f"Total time: {elapsed_s / 60:.1f} min (`bash scripts/demo.sh`, 2 CPU cores).", ""]
    out += ["## Planning, open loop", "", table(opened, "open_loop"), ""]
    if closed:
        out += ["## Planning, closed loop", "", table(closed, "closed_loop"), ""]
    claims = claim_section(demo_dir)
    if claims:
        out += ["## RLFT against SFT and against the controls", "",
                f"The claim holds when overlap and off-road rates both fall with McNemar p < {VERDICT_MAX_P} (open "
                f"loop, median plan) and ADE@8s's interval ends at or below {100 * VERDICT_MAX_ADE_RELATIVE:+.0f} %; "
                "otherwise it is not shown. The controls: the same RLFT with shuffled rewards, and SFT's plans driven "
                "as far as RLFT's (driving less far alone lowers both rates).", ""] + claims + [""]
    trends = [trend_line(label, t) for label, run in (("RLFT", "rlft"), ("the shuffled-reward control", "control"))
              if (t := run_trend(demo_dir / run)) is not None]
    if trends:
        out += ["## Sampled cost on the training scenes, by policy version", "", TREND_PREFACE, ""] + trends + [""]
    out += ["## Imitation, open loop", "", table(opened, "open_loop", IMITATION_COLUMNS), ""]
    if opened:
        planning_plot({**opened, **{k: {**v, "closed_loop": closed.get(k, v)["closed_loop"]} for k, v in opened.items()}},
                      demo_dir / "planning.png")
        divergence_plot(closed or opened, demo_dir / "compounding.png")
        out += ["![planning metrics](planning.png)", "", "![compounding error](compounding.png)", ""]
    path = demo_dir / "report.md"
    path.write_text("\n".join(out))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__)
    p.add_argument("demo_dir", nargs="?", default="runs/demo", help="demo run directory (default: runs/demo)")
    p.add_argument("--elapsed-s", type=float, default=None, help="wall time of the whole demo, for the report [s]")
    add_debug_flag(p)
    args = p.parse_args(argv)
    path = demo_report(Path(args.demo_dir), args.elapsed_s)
    print(path.read_text())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
