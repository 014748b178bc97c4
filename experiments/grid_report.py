"""runs/reproduce/report.md from the grid's evaluations (mean ± std over seeds), the w_o trade-off plot,
and the README's generated results block."""
from __future__ import annotations

import json
import math
from pathlib import Path

from experiments.claims import RATE_LABELS, comparison_line, sampled_line
from experiments.grid import (ABLATION_COLUMNS, ALPHA_SWEEP, CLOSED_LOOP, COUNTERFACTUAL_SWEEP,
                              DEFAULT_ALPHA, DEFAULT_RLFT, LEVEL_SWEEP, NO_REWARD, RLFT_VARIANTS, SAMPLED, SFT_LABELS,
                              SFT_VARIANTS, SHUFFLED, W_O_SWEEP, eval_dir, rlft_dir)
from experiments.report import IMITATION_COLUMNS, PLANNING_COLUMNS, decoding, replan_period
from magnified.rl.trend import TREND_PREFACE, run_trend, trend_line
from sim.compare import Comparison, compare_dirs, compare_pooled, verdict, write_outputs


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


def run_dirs(root: Path, name: str, seeds: list[int], loop: str, rl_seeds: int) -> list[tuple[str | None, Path]]:
    """(label, eval dir) of every run of `name` that may exist: one per seed, and for RLFT one per (seed, RL seed)."""
    if name == "constant_velocity":
        return [(None, eval_dir(root, name, None, loop))]
    if name.startswith("rlft_"):
        return [(f"{s}.{r}", eval_dir(root, name, s, loop, r)) for s in seeds for r in range(rl_seeds)]
    return [(str(s), eval_dir(root, name, s, loop)) for s in seeds]


def collect(root: Path, seeds: list[int], rl_seeds: int = 1) -> dict:
    """{loop: {name: {metric: [value per run]}}} from every finished evaluation under root/eval; a run is a seed
    (SFT) or a seed.RL-seed pair (RLFT)."""
    out: dict = {"open": {}, "closed": {}, "closed_idm": {}}
    names = (["constant_velocity"] + list(SFT_VARIANTS) + [f"rlft_{v}" for v in RLFT_VARIANTS])
    for loop in out:
        key = "open_loop" if loop == "open" else "closed_loop"
        for name in names:
            dirs = run_dirs(root, name, seeds, loop, rl_seeds)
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
    head = "| | runs | " + " | ".join(c[1] for c in columns) + " |"
    lines = [head, "|---|---|" + "---|" * len(columns)]
    for name, label in labels.items():
        if name in rows:
            r = rows[name]
            lines.append(f"| {label} | {len(r['num_scenes'])} | " + " | ".join(cell(r.get(k)) for k, _ in columns) + " |")
    return "\n".join(lines)


def rlft_label(variant: str) -> str:
    if variant == DEFAULT_RLFT:
        return f"RLFT (w_o = 0.5, α = {DEFAULT_ALPHA}, the alternatives, λ = 30)"
    if variant == SAMPLED:
        return "RLFT, the sampled gradient (λ = 0, α = 0.7, token level)"
    if variant == "sequence":
        return "RLFT, the sampled gradient, sequence-level reward"
    if variant == "counterfactual=3":
        return "RLFT, the sampled gradient and λ = 3"
    if variant == NO_REWARD:
        return "RLFT, no reward (control)"
    if variant == SHUFFLED:
        return "RLFT, shuffled reward (control)"
    if variant == CLOSED_LOOP:
        return "RLFT, closed-loop actors"
    key, value = variant.split("=")
    return f"RLFT, {'α' if key == 'alpha' else key} = {value}"


def pooled(root: Path, base: str, other: str, seeds: list[int], loop: str, rl_seeds: int,
           base_has_rl_seeds: bool = False) -> tuple[Comparison | None, list[Comparison]]:
    """`other` against `base`, paired scene by scene and pooled over every finished (seed, RL seed) run, and each
    run's own comparison (for the spread). The base is the run's SFT, or (a control) the same seed pair."""
    pairs = []
    for s in seeds:
        for r in range(rl_seeds):
            b = eval_dir(root, base, s, loop, r if base_has_rl_seeds else None)
            o = eval_dir(root, other, s, loop, r)
            if (b / "metrics.json").exists() and (o / "metrics.json").exists():
                pairs.append((b, o))
    if not pairs:
        return None, []
    return compare_pooled(pairs), [compare_dirs(b, o) for b, o in pairs]


def spread_line(runs: list[Comparison], section: str) -> str:
    """Each run's relative change of the two rates, and how many runs the verdict holds in."""
    parts = []
    for key, label in RATE_LABELS.items():
        vals = [c.rates[section][key].relative_change for c in runs if key in c.rates.get(section, {})]
        vals = [v for v in vals if v is not None]
        if vals:
            parts.append(f"{label} {100 * min(vals):+.1f} … {100 * max(vals):+.1f} %")
    holds = sum(verdict(c) == "holds" for c in runs)
    return (f"  - spread over the {len(runs)} runs: " + ", ".join(parts)
            + (f"; the claim holds in {holds} of {len(runs)} runs alone" if section == "open_loop" else ""))


def claim_section(root: Path, seeds: list[int], rl_seeds: int) -> list[str]:
    """The claim, pooled over runs: RLFT and each control against SFT, and RLFT against each control; written as
    compare.json / compare.md under root/compare/ as well."""
    lines = []
    cells = [(f"rlft_{DEFAULT_RLFT}", "sft", "RLFT vs SFT", False),
             (f"rlft_{SHUFFLED}", "sft", "the shuffled-reward control vs SFT", False),
             (f"rlft_{NO_REWARD}", "sft", "the no-reward control vs SFT", False),
             (f"rlft_{DEFAULT_RLFT}", f"rlft_{SHUFFLED}", "RLFT vs the shuffled-reward control", True),
             (f"rlft_{DEFAULT_RLFT}", f"rlft_{NO_REWARD}", "RLFT vs the no-reward control", True),
             (f"rlft_{CLOSED_LOOP}", "sft", "closed-loop RLFT vs SFT", False),
             (f"rlft_{CLOSED_LOOP}", f"rlft_{DEFAULT_RLFT}", "closed-loop RLFT vs open-loop RLFT", True)]
    for other, base, what, paired_seeds in cells:
        for loop, section in (("open", "open_loop"), ("closed", "closed_loop"), ("closed_idm", "closed_loop")):
            c, runs = pooled(root, base, other, seeds, loop, rl_seeds, paired_seeds)
            if c is None:
                continue
            write_outputs(c, root / "compare" / f"{other}_vs_{base}_{loop}")
            agents = ", IDM agents" if loop == "closed_idm" else ""
            lines.append(comparison_line(f"{what}{agents} (pooled over {len(runs)} runs)", c, section))
            if loop == "open" and (s := sampled_line(what, c)):
                lines.append(s)
            if len(runs) > 1:
                lines.append(spread_line(runs, section))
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


def write_report(root: Path, seeds: list[int], rl_seeds: int = 1) -> Path:
    data = collect(root, seeds, rl_seeds)
    opened, closed = data["open"], data["closed"]
    n = next((r["num_scenes"][0] for r in opened.values()), 0)
    times = run_times(root)
    how = sorted({r["decoding"] for name, r in opened.items() if name != "constant_velocity"})
    every = " / ".join(sorted({r["replan"] for r in closed.values()})) or "(not evaluated yet)"
    out = ["# MAGNIFIED: the paper's experiments at the embedded scale", "",
           f"`python -m experiments.reproduce`, seeds {', '.join(map(str, seeds))} ({rl_seeds} RL seeds each for the "
           f"claim's cells); a table's number is the mean ± standard deviation over runs, on {n} eval scenes, {' / '.join(how) or 'no model evaluated yet'}. "
           "Open loop executes the t=0 plan; closed loop "
           f"re-plans every {every}."
           + (f" RLFT ran as {mode}." if (mode := rlft_mode(root)) else "")
           + f" {compute_line(times)}", ""]
    imitation_labels = {"constant_velocity": "constant velocity", **SFT_LABELS, f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
    out += ["## Imitation (open loop)", "", md_table(opened, imitation_labels, IMITATION_COLUMNS), ""]
    planning_labels = {"constant_velocity": "constant velocity", "sft": "SFT", f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
    for loop, rows in (("open", opened), ("closed", closed)):
        out += [f"## Planning ({loop} loop)", "", md_table(rows, planning_labels, PLANNING_COLUMNS), ""]
    claims = claim_section(root, seeds, rl_seeds)
    out += ["## The claim: RLFT (w_o = 0.5) against SFT and against the controls", "",
            "Paired on the same scenes and pooled over every finished (seed, RL seed) run, as `python -m sim.compare` "
            "computes it: rates with exact McNemar p-values and delta-method intervals, means with paired bootstrap "
            "intervals. The claim holds when overlap and off-road rates both fall with p < 0.05 (open loop) and "
            "ADE@8s's interval ends at or below +10 %; otherwise it is not shown. The pooled pairs share each scene "
            "across runs, so read p as a summary over runs.", ""] + (claims or ["- not evaluated yet"]) + [""]
    trends = [trend_line(f"{rlft_label(v)}, SFT seed {s}, RL seed {r}", t) for v in (DEFAULT_RLFT, SHUFFLED, NO_REWARD, CLOSED_LOOP)
              for s in seeds for r in range(rl_seeds) if (t := run_trend(rlft_dir(root, v, s, r))) is not None]
    if trends:
        out += ["## Sampled cost on the training scenes, by policy version", "", TREND_PREFACE, ""] + trends + [""]
    controls = {f"rlft_{v}": rlft_label(v) for v in (NO_REWARD, SHUFFLED)}
    if any(name in opened for name in controls):
        labels = {"sft": "SFT", **controls, f"rlft_{DEFAULT_RLFT}": rlft_label(DEFAULT_RLFT)}
        out += ["## Controls (open loop)", "",
                "`reward.scale = 0`: the default cell's updates with every reward 0; `reward.shuffle`: the same "
                "rewards, each batch's permuted across its plans. RLFT's effect is its distance from these rows.",
                "", md_table(opened, labels, ABLATION_COLUMNS), ""]
    for title, sweep in (("w_o trade-off", W_O_SWEEP), ("KL weight α", ALPHA_SWEEP),
                         ("token- vs sequence-level reward", LEVEL_SWEEP),
                         ("counterfactual integer tokens", COUNTERFACTUAL_SWEEP)):
        labels = {"sft": "SFT", **{f"rlft_{v}": rlft_label(v) for v in sweep}}
        out += [f"## Ablation: {title} (open loop)", "", md_table(opened, labels, ABLATION_COLUMNS), ""]
    if tradeoff_plot(opened, root / "wo_tradeoff.png"):
        out += ["![w_o trade-off](wo_tradeoff.png)", ""]
    report = root / "report.md"
    report.write_text("\n".join(out))
    (root / "results.json").write_text(json.dumps({"seeds": seeds, "rl_seeds": rl_seeds, "metrics": data,
                                                  "wall_s": times}, indent=1))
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


def sections(lines: list[str], titles: tuple[str, ...]) -> list[str]:
    """The report sections (from a heading to the next) whose heading text starts with one of `titles`."""
    out, keep = [], False
    for line in lines:
        if line.startswith("#"):
            keep = any(line.lstrip("#").strip().startswith(t) for t in titles)
        if keep:
            out.append(line)
    return out


README_SECTIONS = ("Planning, open loop", "RLFT against SFT")  # the demo's, in the README; the rest in docs/results.md


def update_readme(readme: Path, reproduce_root: Path, demo_root: Path, docs: Path) -> None:
    """Write docs/results.md (the demo's and the grid's full reports) and the README's short results block
    (the demo's open-loop table and its paired comparisons), both from runs/demo/report.md and
    runs/reproduce/report.md."""
    docs.mkdir(parents=True, exist_ok=True)
    results = docs.parent / "results.md"
    link = docs.relative_to(readme.parent).as_posix() if docs.is_relative_to(readme.parent) else str(docs)
    full = ["# Results", "", "Generated by `python -m experiments.reproduce --update-readme README.md` from "
            f"`{demo_root}/report.md` (`bash scripts/demo.sh`) and `{reproduce_root}/report.md` "
            "(`python -m experiments.reproduce`); do not edit by hand.", ""]
    block = [README_BEGIN, ""]
    demo = demo_root / "report.md"
    if demo.exists():
        body = report_body(demo, docs, "demo", docs.name)
        full += ["## The demo (`bash scripts/demo.sh`)", ""] + body + [""]
        frame = docs / "closed_loop_rlft.png"
        if video_frame(demo_root / "eval" / "closed" / "rlft" / "videos", frame):
            full += ["A closed-loop rollout of the RLFT policy (a frame of "
                     f"`{demo_root}/eval/closed/rlft/videos/*.mp4`):", "", f"![closed-loop RLFT]({docs.name}/{frame.name})", ""]
        for x in [x for x in body[:6] if x and not x.startswith("#")][:2]:
            block += [x, ""]
        block += [x.replace(f"]({docs.name}/", f"]({link}/") for x in sections(body, README_SECTIONS)]
        while block[-1] == "":
            block.pop()
    rep, results_json = reproduce_root / "report.md", reproduce_root / "results.json"
    evaluated = json.loads(results_json.read_text()).get("metrics", {}) if results_json.exists() else {}
    if rep.exists() and any(evaluated.values()):  # a grid with nothing evaluated yet says nothing
        full += ["## The experiments (`python -m experiments.reproduce`)", ""] + report_body(rep, docs, "reproduce", docs.name)
    block += ["", f"The full reports, with the grid's ablations and controls: [docs/results.md]"
              f"({results.relative_to(readme.parent).as_posix() if results.is_relative_to(readme.parent) else results}).",
              "", README_END]
    results.write_text("\n".join(full) + "\n")
    text = readme.read_text()
    if README_BEGIN in text and README_END in text:
        head_text, rest = text.split(README_BEGIN, 1)
        tail = rest.split(README_END, 1)[1]
    else:
        raise SystemExit(f"error: {readme} has no results block: add the lines\n{README_BEGIN}\n{README_END}")
    readme.write_text(head_text + "\n".join(block) + tail)
