"""Paired comparison of two `python -m sim.closed_loop_eval` directories on the same scenes."""
from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import math
import operator
import re
import sys
from pathlib import Path

import numpy as np

from sim.eval import kinds
from sim.eval.paired import (MEAN_METHOD, MIN_RESAMPLES, RATE_METHOD, MeanComparison, RateComparison, paired_mean,
                             paired_rate)
from magnified.errors import MagnifiedError, add_debug_flag, run_command

RATE_KEYS = ("overlap_rate", "offroad_rate", "parse_failure_rate", "kinematic_infeasibility_rate")  # 0/1 per scene
CONTINUOUS_KEYS = ("ade_3s", "ade_5s", "ade_8s", "fde_3s", "fde_5s", "fde_8s", "overlap_count", "route_progress",
                   "route_progress_capped")
# means computed here from a per-scene metric: key -> (that metric, the function of its values).
# route_progress_capped: route progress clipped to [0, 1], so distance past where the logged ego ended earns nothing;
# nuPlan's ego_expert_progress_along_route_ratio clips its ratio so (the log's progress floored at 10 m there; here a
# scene whose log moves 1 m or less has no route progress)
DERIVED_KEYS = {"route_progress_capped": ("route_progress", lambda v: np.clip(v, 0.0, 1.0))}
SAMPLE_KEYS = ("overlap_rate", "offroad_rate", "ade_8s", "overlap_count")  # per-scene means over K sampled plans
SECTIONS = ("open_loop", "closed_loop")  # the per-scene metric records
# closed loop: parse_failure_rate is the share of a drive's plans that failed to parse, a mean, not a 0/1 rate
SHARE_KEYS = {"closed_loop": ("parse_failure_rate",)}
SAMPLES = "samples"  # a per_scene line's optional means over K sampled plans
SAMPLES_SECTION = "samples_open_loop"  # its section in the comparison
TITLES = {"open_loop": "open loop", "closed_loop": "closed loop", SAMPLES_SECTION: "sampled plans, open loop"}

# docs/design.md, "Claims": judged on the open-loop records.
VERDICT_SECTION = "open_loop"
VERDICT_RATES = ("overlap_rate", "offroad_rate")  # each must fall ...
VERDICT_MAX_P = 0.05  # ... with McNemar p below this
VERDICT_ADE_KEY = "ade_8s"
VERDICT_MAX_ADE_RELATIVE = 0.10  # upper end of ADE@8s's relative-change interval, at most +10 %
HOLDS, NOT_SHOWN = "holds", "not shown"


class CompareError(MagnifiedError, ValueError):
    """Bad input; the message reads `<what>, <where>`."""


@dataclasses.dataclass(frozen=True)
class Comparison:
    """OTHER against BASE: rates[section][key] and continuous[section][key], sections as in TITLES."""
    base: str
    other: str
    num_scenes: int
    paired_by: tuple[str, ...]
    seed: int
    resamples: int
    rates: dict[str, dict[str, RateComparison]]
    continuous: dict[str, dict[str, MeanComparison]]

    def to_json(self) -> dict:
        """compare.json: this dataclass's fields, the methods, the verdict and its checks (non-finite -> null)."""
        d = dataclasses.asdict(self)
        d["methods"] = {"rates": RATE_METHOD, "continuous": MEAN_METHOD,
                        "mcnemar": "exact: binomtest(broken, fixed + broken, 0.5), two-sided; 1 with no discordant scene"}
        d["verdict_checks"] = verdict_checks(self)
        d["verdict"] = verdict(self)
        return json.loads(json.dumps(d), parse_constant=lambda _: None)  # non-finite floats -> null, tuples -> lists


def _name(key: tuple) -> str:
    return repr(key[0]) if key[1] is None else f"{key[0]!r} at time_index {key[1]}"


def load_per_scene(directory) -> dict[tuple[str, int | None], dict]:
    """directory/per_scene.jsonl as {(scenario_id, time_index or None): line}, in file order; duplicates refused."""
    path = Path(directory) / "per_scene.jsonl"
    if not path.is_file():
        raise CompareError(f"no per_scene.jsonl (write one with python -m sim.closed_loop_eval), {directory}")
    records, first_line = {}, {}  # key -> line, key -> its line number
    with open(path) as f:
        for line_no, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise CompareError(f"bad JSON ({e.msg}), {path}:{line_no}") from None
            if not isinstance(rec, dict) or rec.get("scenario_id") is None:
                raise CompareError(f"a line without a scenario_id, {path}:{line_no}")
            t = rec.get("time_index")
            if t is not None and (isinstance(t, bool) or not isinstance(t, int)):
                raise CompareError(f"time_index {t!r} is not an integer, {path}:{line_no}")
            key = (str(rec["scenario_id"]), t)
            if key in records:
                raise CompareError(f"duplicate scene {_name(key)} (first on line {first_line[key]}), {path}:{line_no}")
            records[key], first_line[key] = rec, line_no
    if not records:
        raise CompareError(f"no scenes, {path}")
    return records


def _by_scenario_id(records: dict, path: Path) -> dict:
    """records keyed by (scenario_id, None): for pairing with a file written before time_index existed."""
    out: dict = {}
    for (sid, _), rec in records.items():
        if out.setdefault((sid, None), rec) is not rec:
            raise CompareError(f"scene {sid!r} appears twice and the other side has no time_index to tell them "
                               f"apart, {path / 'per_scene.jsonl'}")
    return out


def _pair(base_dir: Path, other_dir: Path, base: dict, other: dict) -> tuple[list, list, tuple[str, ...]]:
    """The two sides' lines in BASE's order, paired by key; refuses, naming the first scene not on both sides."""
    timed = [any(t is not None for _, t in side) for side in (base, other)]
    paired_by: tuple[str, ...] = ("scenario_id", "time_index") if all(timed) else ("scenario_id",)
    if timed[0] != timed[1]:
        base, other = _by_scenario_id(base, base_dir), _by_scenario_id(other, other_dir)
    differ = len(set(base) ^ set(other))
    for have, lack, have_dir, lack_dir in ((base, other, base_dir, other_dir), (other, base, other_dir, base_dir)):
        for key in have:
            if key not in lack:
                raise CompareError(f"scene {_name(key)} of {have_dir / 'per_scene.jsonl'} is missing "
                                   f"({differ} scenes are not on both sides), {lack_dir / 'per_scene.jsonl'}")
    return list(base.values()), [other[k] for k in base], paired_by


def _column(lines: list[dict], section: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(n,) float values of lines[i][section][key] and (n,) bool valid: present, not null, finite, `_valid` not False.
    A DERIVED_KEYS key reads its source metric and maps the values."""
    key, derive = DERIVED_KEYS.get(key, (key, None))
    values, valid = np.zeros(len(lines)), np.zeros(len(lines), bool)
    for i, line in enumerate(lines):
        rec = line.get(section)
        if not isinstance(rec, dict) or rec.get(key) is None or rec.get(key + "_valid", True) is False:
            continue
        try:
            values[i] = float(rec[key])
        except (TypeError, ValueError):
            raise CompareError(f"{section}.{key} is not a number ({rec[key]!r}), scene {line['scenario_id']!r}") from None
        valid[i] = math.isfinite(values[i])
    return (values if derive is None else derive(values)), valid


def paired_lines(base: Path, other: Path) -> tuple[list[dict], list[dict], tuple[str, ...]]:
    """The per-scene lines of two eval directories, paired scene by scene; raises CompareError on bad input."""
    base, other = Path(base), Path(other)
    sides = [load_per_scene(base), load_per_scene(other)]
    for d, recs in zip((base, other), sides):  # metrics.json agrees on the scene count (catches a truncated file)
        try:
            declared = json.loads((d / "metrics.json").read_text()).get("num_scenes")
        except (OSError, ValueError, AttributeError):
            raise CompareError(f"no metrics.json object (not a sim.closed_loop_eval directory), {d}") from None
        if isinstance(declared, int) and declared != len(recs):
            raise CompareError(f"metrics.json says {declared} scenes but per_scene.jsonl has {len(recs)}, {d}")
    return _pair(base, other, *sides)


WHERE = re.compile(r"^(open_loop|closed_loop)\.(\w+)\s*(<=|>=|<|>)\s*([-+0-9.eE]+)$")
WHERE_SCENARIO = re.compile(r"^scenario_id\s*=\s*(\S+)$")
OPERATORS = {"<=": operator.le, ">=": operator.ge, "<": operator.lt, ">": operator.gt}
WHERE_FORMS = ("SECTION.METRIC OP VALUE with SECTION open_loop or closed_loop and OP one of <= >= < > (e.g. "
               "closed_loop.route_progress<=2), or scenario_id=GLOB (e.g. scenario_id=syn-curve-*)")


def where_base(b_lines: list[dict], o_lines: list[dict], where: str) -> tuple[list[dict], list[dict]]:
    """The pairs whose BASE line meets `where`: "SECTION.METRIC OP VALUE" (e.g. closed_loop.route_progress<=2), a
    subgroup chosen by the baseline's outcome alone, so OTHER's results do not choose its scenes; or
    "scenario_id=GLOB" (fnmatch, e.g. scenario_id=syn-curve-*), a subgroup chosen before either was run. A pair
    whose BASE metric is missing or invalid is left out."""
    m, by_id = WHERE.match(where.strip()), WHERE_SCENARIO.match(where.strip())
    if by_id is not None:
        keep = [i for i, x in enumerate(b_lines) if fnmatch.fnmatchcase(str(x.get("scenario_id", "")), by_id.group(1))]
    elif m is not None:
        section, key, op, value = m.group(1), m.group(2), OPERATORS[m.group(3)], float(m.group(4))
        values, valid = _column(b_lines, section, key)
        keep = [i for i in range(len(b_lines)) if valid[i] and op(values[i], value)]
    else:
        raise CompareError(f"--where wants {WHERE_FORMS}, not {where!r}")
    if not keep:
        raise CompareError(f"no scene of BASE meets {where!r}, --where")
    return [b_lines[i] for i in keep], [o_lines[i] for i in keep]


def compare_dirs(base: Path, other: Path, seed: int = 0, resamples: int = MIN_RESAMPLES,
                 where: str | None = None) -> Comparison:
    """OTHER against BASE, paired scene by scene (only where BASE meets `where`, see where_base); raises
    CompareError on bad input."""
    return compare_pooled([(base, other)], seed, resamples, where)


def compare_pooled(pairs: list[tuple[Path, Path]], seed: int = 0, resamples: int = MIN_RESAMPLES,
                   where: str | None = None) -> Comparison:
    """Several (BASE, OTHER) directory pairs pooled into one paired sample: e.g. one SFT against each of its
    RL seeds, every (scene, RL seed) a pair. The pairs share each base scene, so read the p-values as a
    summary over seeds, not as independent scenes. `where`: only the pairs whose BASE meets it (where_base)."""
    if not pairs:
        raise CompareError("no directory pairs to pool, compare_pooled")
    b_all, o_all, paired_by = [], [], ()
    for base, other in pairs:
        b, o, paired_by = paired_lines(base, other)
        b_all += b
        o_all += o
    if where is not None:
        b_all, o_all = where_base(b_all, o_all, where)
    names = lambda i: "+".join(sorted({str(p[i]) for p in pairs}))  # noqa: E731
    return compare_lines(names(0) + where_label(where), names(1), b_all, o_all, paired_by, seed, resamples)


def where_label(where: str | None) -> str:
    """The suffix of BASE's name in a comparison restricted by `where` ("" without one)."""
    return f" (only the scenes where its {where.strip()})" if where is not None else ""


def compare_lines(base: str, other: str, b_lines: list[dict], o_lines: list[dict], paired_by: tuple[str, ...],
                  seed: int = 0, resamples: int = MIN_RESAMPLES) -> Comparison:
    """OTHER's lines against BASE's, already paired (b_lines[i] and o_lines[i] are one scene)."""
    if resamples < MIN_RESAMPLES:
        raise CompareError(f"{resamples} bootstrap resamples are fewer than {MIN_RESAMPLES}, --resamples")
    rates, continuous = {}, {}  # section -> key -> RateComparison / MeanComparison
    plan = [(s, s, tuple(k for k in RATE_KEYS if k not in SHARE_KEYS.get(s, ())), CONTINUOUS_KEYS + SHARE_KEYS.get(s, ()))
            for s in SECTIONS]
    if all(any(isinstance(x.get(SAMPLES), dict) for x in side) for side in (b_lines, o_lines)):
        extra = sorted({k for x in b_lines + o_lines for k in (x.get(SAMPLES) or {}) if k not in SAMPLE_KEYS + ("k",)})
        plan.append((SAMPLES, SAMPLES_SECTION, (), SAMPLE_KEYS + tuple(extra)))
    for source, section, rate_keys, mean_keys in plan:
        for key in rate_keys + mean_keys:
            (bv, bok), (ov, ook) = _column(b_lines, source, key), _column(o_lines, source, key)
            ok = bok & ook
            if not ok.any():
                continue
            if key in rate_keys:
                try:
                    rates.setdefault(section, {})[key] = paired_rate(bv, ov, ok)
                except ValueError as e:
                    raise CompareError(f"{e}, {source}.{key}") from None
            else:
                continuous.setdefault(section, {})[key] = paired_mean(bv, ov, ok, seed, resamples)
    return Comparison(base, other, len(b_lines), paired_by, seed, resamples, rates, continuous)


def verdict_checks(comparison) -> dict[str, bool]:
    """Each claim of docs/design.md's "Claims", on a Comparison or a loaded compare.json: key -> whether it holds."""
    d = dataclasses.asdict(comparison) if isinstance(comparison, Comparison) else comparison
    rates = d.get("rates", {}).get(VERDICT_SECTION, {})
    checks = {}
    for key in VERDICT_RATES:
        r = rates.get(key)
        checks[key] = bool(r) and r["fixed"] > r["broken"] and r["mcnemar_p"] < VERDICT_MAX_P
    ade = d.get("continuous", {}).get(VERDICT_SECTION, {}).get(VERDICT_ADE_KEY) or {}
    ci = ade.get("relative_ci")
    checks[VERDICT_ADE_KEY] = ci is not None and ci[1] is not None and ci[1] <= VERDICT_MAX_ADE_RELATIVE
    return checks


def verdict(comparison) -> str:
    """HOLDS when overlap and off-road rates fall with McNemar p < VERDICT_MAX_P (open loop) and ADE@8s's
    relative-change interval ends at or below +VERDICT_MAX_ADE_RELATIVE; else NOT_SHOWN."""
    return HOLDS if all(verdict_checks(comparison).values()) else NOT_SHOWN


def _num(x, percent: bool = False) -> str:
    return "—" if x is None else f"{100 * x:+.1f} %" if percent else f"{x:.4f}"


def _ci(ci, scale: float = 100.0, fmt: str = "+.1f") -> str:
    return "" if ci is None else f" [{scale * ci[0]:{fmt}}, {scale * ci[1]:{fmt}}]"


def to_markdown(comparison: Comparison) -> str:
    """compare.md: the rates table, the continuous table and the verdict."""
    c = comparison
    lines = [f"## {c.other} vs {c.base}: {c.num_scenes} scenes paired by {', '.join(c.paired_by)}", "",
             "Rates (share of scenes that fail). Relative change = other / base - 1, 95 % CI by the delta method; "
             "fixed = base failed, other passed; broken = base passed, other failed; exact McNemar p.", "",
             "| section | metric | n | base | other | Δ | relative change [95 % CI] | fixed | broken | McNemar p |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for section, table in c.rates.items():
        for key, r in table.items():
            lines.append(f"| {TITLES[section]} | {key} | {r.n} | {_num(r.base_rate)} | {_num(r.other_rate)} | "
                         f"{_num(r.difference)} | {_num(r.relative_change, True)}{_ci(r.relative_ci)} | {r.fixed} | "
                         f"{r.broken} | {r.mcnemar_p:.3g} |")
    lines += ["", f"Continuous metrics (paired means). 95 % paired bootstrap CI over scenes, {c.resamples} resamples, "
              f"seed {c.seed}.", "",
              "| section | metric | n | base | other | Δ [95 % CI] | relative change [95 % CI] |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for section, table in c.continuous.items():
        for key, m in table.items():
            lines.append(f"| {TITLES[section]} | {key} | {m.n} | {_num(m.base_mean)} | {_num(m.other_mean)} | "
                         f"{_num(m.difference)}{_ci(m.difference_ci, 1.0, '.4f')} | "
                         f"{_num(m.relative_change, True)}{_ci(m.relative_ci)} |")
    checks = verdict_checks(c)
    said = [f"{key} {'falls' if checks[key] else 'not shown to fall'} with p < {VERDICT_MAX_P}" for key in VERDICT_RATES]
    said.append(f"{VERDICT_ADE_KEY}'s interval {'ends' if checks[VERDICT_ADE_KEY] else 'not shown to end'} at or below "
                f"{100 * VERDICT_MAX_ADE_RELATIVE:+.0f} %")
    lines += ["", f"**Verdict ({TITLES[VERDICT_SECTION]}): {verdict(c)}** — {'; '.join(said)}."]
    return "\n".join(lines) + "\n"


def by_kind_markdown(b_lines: list[dict], o_lines: list[dict]) -> str:
    """The by-kind table (sim.eval.kinds) of paired lines, from their open-loop records."""
    columns = {key: (_column(b_lines, kinds.SECTION, key), _column(o_lines, kinds.SECTION, key))
               for key in kinds.KIND_RATES + (kinds.PROGRESS,)}
    return kinds.kinds_markdown(kinds.kind_rows([x["scenario_id"] for x in b_lines], columns))


def write_outputs(comparison: Comparison, out: Path, extra_markdown: str = "") -> None:
    """out/compare.json (atomically) and out/compare.md (with `extra_markdown` after the verdict)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "compare.json.tmp"
    tmp.write_text(json.dumps(comparison.to_json(), indent=2) + "\n")
    tmp.replace(out / "compare.json")
    (out / "compare.md").write_text(to_markdown(comparison) + extra_markdown)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m sim.compare", description=__doc__.splitlines()[0])
    p.add_argument("base", type=Path, help="the baseline eval directory (metrics.json + per_scene.jsonl), e.g. SFT's")
    p.add_argument("other", type=Path, help="the eval directory judged against BASE, on the same scenes")
    p.add_argument("--out", type=Path, default=None,
                   help="directory to write compare.json and compare.md into (default: OTHER)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap's numpy Generator (default: 0)")
    p.add_argument("--resamples", type=int, default=MIN_RESAMPLES,
                   help=f"bootstrap resamples per continuous metric, at least {MIN_RESAMPLES} (default: {MIN_RESAMPLES})")
    p.add_argument("--by-kind", action="store_true",
                   help="also tabulate the open-loop rates' fixed and broken scenes and the route progress by "
                        "scenario kind (synthetic scenes: syn-<kind>-s<seed>-<index>)")
    p.add_argument("--where", default=None, metavar="SECTION.METRIC<=VALUE",
                   help="compare only the scenes where BASE's metric meets the condition (OP one of <= >= < >), "
                        "e.g. closed_loop.route_progress<=2, the subgroup chosen by BASE alone; or whose scenario id "
                        "matches a glob, e.g. 'scenario_id=syn-curve-*' (default --out: OTHER/where)")
    add_debug_flag(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out = args.out if args.out is not None else args.other / "where" if args.where else args.other
    try:
        b_lines, o_lines, paired_by = paired_lines(args.base, args.other)
        if args.where is not None:
            b_lines, o_lines = where_base(b_lines, o_lines, args.where)
        comparison = compare_lines(str(args.base) + where_label(args.where), str(args.other), b_lines, o_lines,
                                   paired_by, args.seed, args.resamples)
        extra = "\n" + by_kind_markdown(b_lines, o_lines) if args.by_kind else ""
        write_outputs(comparison, out, extra)
    except (CompareError, OSError) as e:
        if args.debug:
            raise
        what = e if isinstance(e, CompareError) else f"cannot write ({e.strerror}), {e.filename or out}"
        print(f"error: {what}", file=sys.stderr)
        return 2
    print(to_markdown(comparison) + extra, end="")
    print(f"wrote {out / 'compare.json'} and {out / 'compare.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
