"""Did a run lower the cost of its own samples? Sampled cost by policy version, read from a run's MCAP archive.

`python -m magnified.rl.trend RUN` reads the overlap and off-road rates and the mean return of the plans the
policy sampled on its own training scenes, by the policy version that sampled them. The plans of one scene's
group are not independent, so each group (the K plans sampled for one scene, `group_id`) is one unit: its mean
cost. Two tests, both with 95 % intervals:
- the fit: a least-squares line of the units' costs on their policy version, over every unit
  (scipy.stats.linregress); its change from the first version to the last, and the slope's two-sided p. It uses
  every unit, so it has more power than the bins when the cost moves steadily.
- the bins: the units split into equal-width bins of policy version, the last bin against the first, by a
  Welch t-test on the units' means (scipy.stats.ttest_ind).
The scenes of two versions differ, so neither test is paired, and their intervals are wider than `sim.compare`'s.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import sys
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from magnified.io.archive import ArchiveError, archive_files, iter_archive

METRICS = ("overlap_rate", "offroad_rate", "return")


@dataclass
class Shift:
    """One metric's mean in the first and the last bin, their difference with a 95 % interval and p."""

    first: float
    last: float
    difference: float
    ci: tuple[float, float]
    p: float

    @property
    def relative_change(self) -> float:
        return self.difference / abs(self.first) if self.first else float("nan")


def units(rollouts, decoding: str = "") -> dict[str, np.ndarray]:
    """One row per group of plans (a rollout without a group id is its own) decoded as `decoding` ("": the
    sampled plans, "median": actor.median_plans' median plans): the group's mean policy version and its mean
    overlap indicator, off-road indicator and return."""
    groups: dict[str, list] = defaultdict(list)
    for i, r in enumerate(rollouts):
        if r.decoding != decoding:
            continue
        groups[f"{r.actor_id}/{r.group_id}" if r.group_id else f"#{i}"].append(
            (r.policy_version, float((r.overlap_counts > 0).any()), float(r.offroad.any()), float(r.token_rewards.sum())))
    rows = np.array([np.mean(g, axis=0) for g in groups.values()]).reshape(-1, 4)
    return {"version": rows[:, 0], "overlap_rate": rows[:, 1], "offroad_rate": rows[:, 2], "return": rows[:, 3]}


def fit(version: np.ndarray, values: np.ndarray) -> Shift:
    """The least-squares line of values on version: its fitted values at the first and the last version, their
    difference with a 95 % interval (the slope's, times the version span) and the slope's two-sided p."""
    lo, hi = float(version.min()), float(version.max())
    if np.ptp(values) == 0:  # every unit the same: no change, and the slope's error is undefined
        return Shift(float(values[0]), float(values[0]), 0.0, (0.0, 0.0), 1.0)
    res = stats.linregress(version, values)
    half = stats.t.ppf(0.975, len(values) - 2) * res.stderr * (hi - lo)
    change = res.slope * (hi - lo)
    return Shift(float(res.intercept + res.slope * lo), float(res.intercept + res.slope * hi), float(change),
                 (float(change - half), float(change + half)), float(res.pvalue))


def trend(rollouts, bins: int = 5, decoding: str = "", scenes: str | None = None) -> dict:
    """Per-bin means, the last bin against the first, and the fit over every version (see the module
    docstring), of the plans decoded as `decoding` (see units); `scenes`: only those of the scenes whose id
    matches that glob (fnmatch, e.g. "syn-curve-*")."""
    rollouts = list(rollouts)
    if scenes is not None:
        rollouts = [r for r in rollouts if fnmatch.fnmatchcase(r.scene_id, scenes)]
    u = units(rollouts, decoding)
    if len(u["version"]) == 0:
        which = f" of a scene matching {scenes!r}" if scenes is not None else ""
        raise ValueError(f"the archive holds no {'median' if decoding else 'sampled'} plans{which}")
    lo, hi = float(u["version"].min()), float(u["version"].max())
    edges = np.linspace(lo, hi, bins + 1)
    index = np.clip(np.searchsorted(edges, u["version"], side="right") - 1, 0, bins - 1)
    table = []
    for b in range(bins):
        sel = index == b
        table.append({"versions": [float(edges[b]), float(edges[b + 1])], "units": int(sel.sum()),
                      **{m: float(u[m][sel].mean()) if sel.any() else float("nan") for m in METRICS}})
    first, last = index == 0, index == bins - 1
    fits = {m: fit(u["version"], u[m]) for m in METRICS} if len(u["version"]) >= 3 and hi > lo else {}
    shifts = {}
    if first.sum() >= 2 and last.sum() >= 2 and hi > lo:
        for m in METRICS:
            a, b = u[m][first], u[m][last]
            if np.ptp(np.concatenate([a, b])) == 0:  # every unit the same: no change, and t is undefined
                shifts[m] = Shift(float(a.mean()), float(b.mean()), 0.0, (0.0, 0.0), 1.0)
                continue
            res = stats.ttest_ind(b, a, equal_var=False)
            ci = res.confidence_interval(0.95)
            shifts[m] = Shift(float(a.mean()), float(b.mean()), float(b.mean() - a.mean()),
                              (float(ci.low), float(ci.high)), float(res.pvalue))
    return {"units": int(len(u["version"])), "versions": [lo, hi], "bins": table, "last_vs_first": shifts,
            "fit": fits}


TESTS = ("last_vs_first", "fit")


def to_json(t: dict) -> dict:
    return {**t, **{k: {m: {**asdict(s), "relative_change": s.relative_change} for m, s in t[k].items()}
                    for k in TESTS}}


def from_json(d: dict) -> dict:
    return {**d, **{k: {m: Shift(v["first"], v["last"], v["difference"], tuple(v["ci"]), v["p"])
                        for m, v in d[k].items()} for k in TESTS}}


def run_trend(run_dir: str | Path, bins: int = 5) -> dict | None:
    """trend() of RUN/rollouts, cached in RUN/trend.json while no archive file is newer; None without rollouts."""
    run_dir = Path(run_dir)
    files = archive_files(run_dir / "rollouts") if (run_dir / "rollouts").is_dir() else []
    if not files:
        return None
    cache = run_dir / "trend.json"
    if cache.exists() and cache.stat().st_mtime >= max(f.stat().st_mtime for f in files):
        d = json.loads(cache.read_text())
        if len(d.get("bins", [])) == bins and all(k in d for k in TESTS):
            return from_json(d)
    try:
        t = trend(iter_archive(run_dir / "rollouts"), bins)
    except ValueError:
        return None
    cache.write_text(json.dumps(to_json(t), indent=1))
    return t


TREND_PREFACE = ("From each run's MCAP archive (`python -m magnified.rl.trend RUN`): the cost of the plans the policy "
                 "sampled on the run's own training scenes, from its first policy version to its last, by a "
                 "least-squares line over every version; each scene's group of plans is one unit (unpaired: the "
                 "versions saw different scenes).")


def trend_line(label: str, t: dict) -> str:
    """One report line: each metric's fitted change from the first version to the last, with the interval and p."""
    names = {"overlap_rate": "overlap rate", "offroad_rate": "off-road rate", "return": "mean return"}
    parts = [f"{names[m]} {s.first:.3f} → {s.last:.3f} ({s.difference:+.3f}, 95 % CI [{s.ci[0]:+.3f}, "
             f"{s.ci[1]:+.3f}]; p = {s.p:.2g})" for m, s in t["fit"].items()]
    lo, hi = t["versions"]
    return (f"- {label}, {t['units']:,} groups of plans, versions {lo:.0f}..{hi:.0f}: "
            + ("; ".join(parts) if parts else "too few versions to compare"))


def format_trend(t: dict, source: str, what: str = "sampled plans") -> str:
    lines = [f"cost of the {what} by policy version, {source}: {t['units']} groups of plans, versions "
             f"{t['versions'][0]:.0f}..{t['versions'][1]:.0f}",
             f"{'versions':>12} {'groups':>7} {'overlap':>8} {'off-road':>9} {'return':>8}"]
    for b in t["bins"]:
        lines.append(f"{b['versions'][0]:5.1f}-{b['versions'][1]:<6.1f} {b['units']:7d} {b['overlap_rate']:8.3f} "
                     f"{b['offroad_rate']:9.3f} {b['return']:8.3f}")
    if not t["last_vs_first"]:
        lines.append("too few groups or versions to compare the last bin with the first")
        return "\n".join(lines)
    for key, heading in (("last_vs_first", "last bin against the first (Welch t on group means; the scenes differ, "
                                             "not paired):"),
                         ("fit", "least-squares line over every version, first version to last (the slope's p):")):
        lines.append(heading)
        for m, s in t[key].items():
            rel = f" ({100 * s.relative_change:+.1f} %)" if np.isfinite(s.relative_change) else ""
            lines.append(f"  {m:12} {s.first:.3f} -> {s.last:.3f}: {s.difference:+.3f}, 95 % CI "
                         f"[{s.ci[0]:+.3f}, {s.ci[1]:+.3f}]{rel}, p = {s.p:.2g}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m magnified.rl.trend", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("path", help="an archive file, RUN/rollouts or RUN")
    parser.add_argument("--bins", type=int, default=5, help="equal-width bins of policy version (default 5)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument("--median", action="store_true",
                        help="the median plans (actor.median_plans), the ones evaluation scores, not the samples")
    parser.add_argument("--scenes", metavar="GLOB",
                        help="only the plans of scenes whose id matches GLOB (fnmatch), e.g. 'syn-curve-*'")
    args = parser.parse_args(argv)
    if args.bins < 2:
        parser.error("--bins must be at least 2")
    try:
        t = trend(iter_archive(args.path), args.bins, "median" if args.median else "", args.scenes)
    except (ArchiveError, ValueError) as e:
        print(f"error: {args.path}: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(to_json(t), indent=1))
    else:
        source = f"{args.path}, scenes {args.scenes}" if args.scenes else args.path
        print(format_trend(t, source, "median plans" if args.median else "sampled plans"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
