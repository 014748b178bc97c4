"""runs/reproduce/report.md from the grid's evaluations (mean ± std over seeds), the w_o trade-off plot,
and the README's generated results block."""
from __future__ import annotations

import json
import math
from pathlib import Path

from experiments.report import IMITATION_COLUMNS, PLANNING_COLUMNS, decoding, replan_period
from experiments.grid import (ABLATION_COLUMNS, ALPHA_SWEEP, DEFAULT_ALPHA, DEFAULT_RLFT, LEVEL_SWEEP, NO_REWARD,
                                 RLFT_VARIANTS, SFT_LABELS, SFT_VARIANTS, W_O_SWEEP, eval_dir)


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
            dirs = [(None, eval_dir(root, name, None, loop))] if name == "constant_velocity" else \
                [(s, eval_dir(root, name, s, loop)) for s in seeds]
            found = [(s, m) for s, m in ((s, load(d)) for s, d in dirs) if m is not None]
            if found:
                ms = [m for _, m in found]
                out[loop][name] = {k: [m[key].get(k) for m in ms] for k in ms[0][key]}
                out[loop][name]["num_scenes"] = [m["num_scenes"] for m in ms]
                out[loop][name]["seed"] = [s for s, _ in found]
                out[loop][name]["decoding"] = " / ".join(sorted({decoding(m) for m in ms}))  # a str: not per seed
                out[loop][name]["replan"] = " / ".join(sorted({replan_period(m) for m in ms}))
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
    if variant == NO_REWARD:
        return "RLFT, no reward (control)"
    key, value = variant.split("=")
    return f"RLFT, {'α' if key == 'alpha' else key} = {value}"


def relative(rows: dict, a: str, b: str, key: str) -> float | None:
    sa, sb = stats(rows.get(a, {}).get(key, [])), stats(rows.get(b, {}).get(key, []))
    if sa is None or sb is None or sb[0] == 0:
        return None
    return (sa[0] - sb[0]) / abs(sb[0])


def claim_verdict(sft: dict, rlft: dict) -> tuple[dict, bool]:
    """Relative change of RLFT against SFT (means of what is given) and whether the claim holds: lower
    overlap and off-road rates, ADE@8s within 10 %."""
    rows = {"sft": sft, "rlft": rlft}
    r = {k: relative(rows, "rlft", "sft", k) for k in ("overlap_rate", "offroad_rate", "ade_8s")}
    holds = None not in r.values() and r["overlap_rate"] < 0 and r["offroad_rate"] < 0 and r["ade_8s"] <= 0.10
    return r, holds


def on_seeds(row: dict, seeds: list[int]) -> dict:
    """A collected row cut down to the given seeds (each must be in row["seed"])."""
    return {k: [v[row["seed"].index(s)] for s in seeds] if isinstance(v, list) else v for k, v in row.items()}


def claim_lines(data: dict, variant: str = DEFAULT_RLFT, loops: tuple[str, ...] = ("open", "closed"),
                what: str = "the claim") -> list[str]:
    """The paper's claim for the RLFT cell `variant` (default: w_o = 0.5) against SFT, on the seeds both have:
    their mean, and each alone. `what` names the verdict ("the claim holds" / "... does NOT hold")."""
    lines = []
    for loop in loops:
        rows = data[loop]
        sft, rlft = rows.get("sft"), rows.get(f"rlft_{variant}")
        if sft is None or rlft is None:
            continue
        shared = [s for s in rlft["seed"] if s in sft["seed"]]
        if not shared:
            continue
        r, holds = claim_verdict(on_seeds(sft, shared), on_seeds(rlft, shared))
        if None in r.values():
            continue
        per_seed = []
        for seed in shared:
            rs, ok = claim_verdict(on_seeds(sft, [seed]), on_seeds(rlft, [seed]))
            if None not in rs.values():
                per_seed.append(f"seed {seed}: {100 * rs['overlap_rate']:+.1f}% / {100 * rs['offroad_rate']:+.1f}% / "
                                f"{100 * rs['ade_8s']:+.1f}% ({'holds' if ok else 'does not hold'})")
        over = "mean over seeds" if len(shared) > 1 else f"seed {shared[0]} only (the others are not finished)"
        lines.append(f"- {loop} loop, {over}: overlap rate {100 * r['overlap_rate']:+.1f}%, off-road rate "
                     f"{100 * r['offroad_rate']:+.1f}%, ADE@8s {100 * r['ade_8s']:+.1f}% → {what} "
                     f"{'holds' if holds else 'does NOT hold'}"
                     + (f"; per seed (overlap / off-road / ADE): {'; '.join(per_seed)}" if len(per_seed) > 1 else ""))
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


def compute_line(times: dict[str, float]) -> str:
    """The summed wall time of the finished steps, per kind (sft/, rlft/, eval/), whenever each ran."""
    kinds = {k: sum(t for name, t in times.items() if name.split("/")[0] == k) for k in ("sft", "rlft", "eval")}
    parts = ", ".join(f"{k.upper() if k != 'eval' else 'evaluation'} {t / 60:.0f} min" for k, t in kinds.items())
    return (f"Compute, summed over the {len(times)} finished steps (steps finished by an earlier, resumed "
            f"run included): {sum(times.values()) / 60:.0f} min ({parts}).")


def rlft_mode(root: Path) -> str:
    """How the finished RLFT cells ran, from their DONE markers: "learner + 2 actor processes" or serial."""
    modes = set()
    for done in root.glob("rlft/*/DONE"):
        try:
            n = int(json.loads(done.read_text()).get("actors", 0))
        except (OSError, ValueError, TypeError, AttributeError):
            continue
        modes.add(f"`python -m learner` + {n} actor processes over Zenoh" if n else "`python -m learner --serial`")
    return " / ".join(sorted(modes))


def write_report(root: Path, seeds: list[int]) -> Path:
    data = collect(root, seeds)
    opened, closed = data["open"], data["closed"]
    n = next((r["num_scenes"][0] for r in opened.values()), 0)
    times = run_times(root)
    how = sorted({r["decoding"] for name, r in opened.items() if name != "constant_velocity"})
    every = " / ".join(sorted({r["replan"] for r in closed.values()})) or "(not evaluated yet)"
    out = ["# MAGNIFIED: the paper's experiments at the embedded scale", "",
           f"`python -m experiments.reproduce`, seeds {', '.join(map(str, seeds))}; every number is the mean ± "
           f"standard deviation over seeds, on {n} eval scenes, {' / '.join(how) or 'no model evaluated yet'}. "
           "Open loop executes the t=0 plan; closed loop "
           f"re-plans every {every}."
           + (f" RLFT ran as {mode}." if (mode := rlft_mode(root)) else "")
           + f" {compute_line(times)}", ""]
    imitation_labels = {"constant_velocity": "constant velocity", **SFT_LABELS, f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
    out += ["## Imitation (open loop)", "", md_table(opened, imitation_labels, IMITATION_COLUMNS), ""]
    planning_labels = {"constant_velocity": "constant velocity", "sft": "SFT", f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
    for loop, rows in (("open", opened), ("closed", closed)):
        out += [f"## Planning ({loop} loop)", "", md_table(rows, planning_labels, PLANNING_COLUMNS), ""]
    out += ["## The claim: RLFT (w_o = 0.5) against SFT", ""] + (claim_lines(data) or ["- not evaluated yet"]) + [""]
    if f"rlft_{NO_REWARD}" in opened:
        labels = {"sft": "SFT", f"rlft_{NO_REWARD}": rlft_label(NO_REWARD), f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
        out += ["## Control: the same RLFT with no reward (open loop)", "",
                "`reward.scale = 0`: the default cell's updates with every reward and penalty 0. What it changes "
                "against SFT is what the update does without any signal; RLFT's effect is its distance from this row.",
                "", md_table(opened, labels, ABLATION_COLUMNS), ""]
        out += claim_lines(data, NO_REWARD, ("open",), "read as RLFT's, the claim") + [""]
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


README_BEGIN = "<!-- results:begin (written by `python -m experiments.reproduce --update-readme`; do not edit by hand) -->"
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
        block += ["### The experiments (`python -m experiments.reproduce`)", ""] + \
            report_body(rep, docs, "reproduce", link) + [""]
    block.append(README_END)
    text = readme.read_text()
    if README_BEGIN in text and README_END in text:
        head, rest = text.split(README_BEGIN, 1)
        tail = rest.split(README_END, 1)[1]
    else:
        raise SystemExit(f"error: {readme} has no results block: add the lines\n{README_BEGIN}\n{README_END}")
    readme.write_text(head + "\n".join(block) + tail)
