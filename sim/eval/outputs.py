"""closed_loop_eval's outputs: metrics.json, per_scene.jsonl, PNG plots and the printed table."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from magnified.metrics.planning import METRIC_KEYS
from sim.eval.results import SceneResult, Summary


def metrics_json(summary: Summary, config: dict, num_scenes: int) -> dict:
    """docs/design.md's metrics.json object."""
    return {"config": config, "num_scenes": int(num_scenes), "open_loop": summary.open_loop,
            "closed_loop": summary.closed_loop, "compounding": summary.compounding}


def _clean(v):
    """JSON-safe values: non-finite floats become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(obj), indent=2) + "\n")
    tmp.replace(path)


def write_per_scene(path: Path, results: list[SceneResult]) -> None:
    with open(path, "w") as f:
        for r in results:
            f.write(json.dumps(_clean(r.to_json())) + "\n")


def plot_divergence(path: Path, summary: Summary, hz: float, title: str) -> None:
    """Log divergence over time: closed loop vs the t0 plan's open-loop error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for key, label in (("log_divergence_by_time", "closed loop (executed ego)"),
                       ("open_loop_error_by_time", "open loop (t0 plan)")):
        v = np.array([np.nan if x is None else x for x in summary.compounding[key]], float)
        ax.plot((np.arange(len(v)) + 1) / hz, v, label=label, linestyle="-" if key.startswith("log") else "--")
    ax.set_xlabel("time after t0 [s]")
    ax.set_ylabel("L2 to the log [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_metrics(path: Path, summary: Summary, title: str) -> None:
    """One small bar pair (open vs closed loop) per metric, since their scales differ."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 4
    rows = math.ceil(len(METRIC_KEYS) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.4 * rows), dpi=100)
    for ax, key in zip(np.ravel(axes), METRIC_KEYS):
        vals = [summary.open_loop.get(key), summary.closed_loop.get(key)]
        ax.bar([0, 1], [0.0 if v is None else v for v in vals], color=["tab:blue", "tab:orange"])
        ax.set_xticks([0, 1], ["open", "closed"])
        ax.set_title(key, fontsize=9)
        for x, v in enumerate(vals):
            ax.text(x, 0.0 if v is None else v, "n/a" if v is None else f"{v:.3g}", ha="center", va="bottom", fontsize=8)
    for ax in np.ravel(axes)[len(METRIC_KEYS):]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def table(summary: Summary) -> str:
    """A short text table: each metric open loop vs closed loop, and the divergence at 3/5/8 s."""
    def fmt(v):
        return "n/a" if v is None else f"{v:.3f}"

    lines = [f"{'metric':<30}{'open loop':>12}{'closed loop':>13}"]
    for key in METRIC_KEYS:
        lines.append(f"{key:<30}{fmt(summary.open_loop.get(key)):>12}{fmt(summary.closed_loop.get(key)):>13}")
    ol, cl = summary.compounding["open_loop_error_by_time"], summary.compounding["log_divergence_by_time"]
    for s in (3, 5, 8):
        i = s * 10 - 1
        if i < len(cl):
            lines.append(f"{f'L2 to log at {s} s [m]':<30}{fmt(ol[i]):>12}{fmt(cl[i]):>13}")
    return "\n".join(lines)
