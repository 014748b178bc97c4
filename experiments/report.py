"""Markdown reports from closed_loop_eval outputs: the paper's planning table, plots, timings."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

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


def change_line(rows: dict[str, dict], a: str, b: str, loop: str) -> str:
    """'RLFT vs SFT: overlap rate -x%, ...' for one loop."""
    parts = []
    for key, label in PLANNING_COLUMNS:
        va, vb = rows[a][loop].get(key), rows[b][loop].get(key)
        if va is None or vb is None:
            continue
        if vb == 0:
            parts.append(f"{label} {va:.3f} vs {vb:.3f}")
        else:
            parts.append(f"{label} {100 * (va - vb) / abs(vb):+.1f}%")
    return f"{a} vs {b} ({loop.replace('_', ' ')}): " + ", ".join(parts)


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


def demo_report(demo_dir: Path, elapsed_s: float | None) -> Path:
    """runs/demo/report.md from runs/demo/eval/{constant_velocity,sft,rlft}/metrics.json."""
    labels = {"constant_velocity": "constant velocity", "sft": "SFT", "rlft": "RLFT"}
    rows = {labels[k]: load_metrics(demo_dir / "eval" / k) for k in labels if (demo_dir / "eval" / k).exists()}
    planning_plot(rows, demo_dir / "planning.png")
    divergence_plot(rows, demo_dir / "compounding.png")
    n = next(iter(rows.values()))["num_scenes"] if rows else 0
    how = f", {decoding(rows['SFT'])}" if "SFT" in rows else ""
    every = f" Closed loop re-plans every {replan_period(rows['SFT'])}." if "SFT" in rows else ""
    out = [f"# MAGNIFIED demo report", "",
           f"Embedded default: synthetic WOMD-format scenes, built-in vision-language planner{how}, {n} eval scenes."
           + every, ""]
    if elapsed_s is not None:
        out += [f"Total time: {elapsed_s / 60:.1f} min (`bash scripts/demo.sh`, 2 CPU cores).", ""]
    for loop in ("open_loop", "closed_loop"):
        out += [f"## Planning, {loop.replace('_', ' ')}", "", table(rows, loop), ""]
    if "SFT" in rows and "RLFT" in rows:
        out += ["## RLFT against SFT", ""]
        out += [f"- {change_line(rows, 'RLFT', 'SFT', loop)}" for loop in ("open_loop", "closed_loop")]
        out += [""]
    out += ["## Imitation, open loop", "", table(rows, "open_loop", IMITATION_COLUMNS), "",
            "![planning metrics](planning.png)", "", "![compounding error](compounding.png)", ""]
    path = demo_dir / "report.md"
    path.write_text("\n".join(out))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__)
    p.add_argument("demo_dir", nargs="?", default="runs/demo", help="demo run directory (default: runs/demo)")
    p.add_argument("--elapsed-s", type=float, default=None, help="wall time of the whole demo, for the report [s]")
    args = p.parse_args(argv)
    path = demo_report(Path(args.demo_dir), args.elapsed_s)
    print(path.read_text())
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
