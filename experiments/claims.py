"""A paired comparison (sim.compare) as report lines: each rate and ADE@8s with its interval and p-value, the verdict."""
from __future__ import annotations

from sim.compare import (SAMPLES_SECTION, TITLES, VERDICT_ADE_KEY, VERDICT_MAX_ADE_RELATIVE, VERDICT_MAX_P,
                         VERDICT_SECTION, Comparison, verdict, verdict_checks)
from sim.eval.paired import MeanComparison, RateComparison

RATE_LABELS = {"overlap_rate": "overlap rate", "offroad_rate": "off-road rate"}
MEAN_LABELS = {"ade_8s": ("ADE@8s", " m")}
SAMPLE_LABELS = {"overlap_rate": "overlap rate", "offroad_rate": "off-road rate", "overlap_count": "overlap count"}


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:+.1f} %"


def _interval(ci) -> str:
    return "" if ci is None else f", 95 % CI [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}] %"


def rate_phrase(label: str, r: RateComparison) -> str:
    """'overlap rate 0.120 → 0.110 (-8.3 %, 95 % CI [...] %; 30 fixed, 22 newly failing; McNemar p = 0.33)'."""
    return (f"{label} {r.base_rate:.3f} → {r.other_rate:.3f} ({_pct(r.relative_change)}{_interval(r.relative_ci)}; "
            f"{r.fixed} fixed, {r.broken} newly failing; McNemar p = {r.mcnemar_p:.2g})")


def mean_phrase(label: str, m: MeanComparison, unit: str = "") -> str:
    """'ADE@8s 2.732 → 2.709 m (-0.9 %, 95 % CI [...] %)', a paired bootstrap interval."""
    return f"{label} {m.base_mean:.3f} → {m.other_mean:.3f}{unit} ({_pct(m.relative_change)}{_interval(m.relative_ci)})"


def verdict_phrase(c: Comparison) -> str:
    checks = verdict_checks(c)
    missing = [RATE_LABELS[k] + f" does not fall with p < {VERDICT_MAX_P}" for k in RATE_LABELS if not checks[k]]
    if not checks[VERDICT_ADE_KEY]:
        missing.append(f"ADE@8s's interval reaches past {100 * VERDICT_MAX_ADE_RELATIVE:+.0f} %")
    return f"**{verdict(c)}**" + (f" ({'; '.join(missing)})" if missing else "")


def comparison_line(what: str, c: Comparison, section: str = VERDICT_SECTION) -> str:
    """One bullet: `what` (e.g. 'RLFT vs SFT'), the section's rates and ADE@8s, and on the open loop the verdict."""
    rates, means = c.rates.get(section, {}), c.continuous.get(section, {})
    parts = [rate_phrase(label, rates[k]) for k, label in RATE_LABELS.items() if k in rates]
    parts += [mean_phrase(label, means[k], unit) for k, (label, unit) in MEAN_LABELS.items() if k in means]
    line = f"- {what}, {TITLES[section]}, {c.num_scenes:,} paired scenes: " + "; ".join(parts)
    if section == VERDICT_SECTION:
        line += f" → {verdict_phrase(c)}"
    return line


def sampled_line(what: str, c: Comparison) -> str | None:
    """The sampled plans' per-scene mean costs (what RLFT optimises), when both sides were scored with --samples."""
    means = c.continuous.get(SAMPLES_SECTION, {})
    parts = [mean_phrase(label, means[k]) for k, label in SAMPLE_LABELS.items() if k in means and means[k].base_mean]
    if not parts:
        return None
    return f"- {what}, {TITLES[SAMPLES_SECTION]} (per-scene means, paired bootstrap): " + "; ".join(parts)
