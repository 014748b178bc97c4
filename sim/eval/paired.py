"""Paired statistics over scenes: exact McNemar tests and ratio intervals for 0/1 outcomes, bootstrap intervals for means."""
from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
from scipy import stats

CONFIDENCE = 0.95  # of every interval
MIN_RESAMPLES = 2000  # bootstrap resamples per metric, at least (compare_dirs and the CLI)
BOOTSTRAP_CHUNK = 4_000_000  # values per vectorised bootstrap batch (bounds memory on large evals)
BCA_MAX_SCENES = 5000  # BCa's jackknife costs O(n^2); above this many scenes, percentile intervals (they converge)
RATE_METHOD = ("relative change = other rate / base rate - 1; its interval is the delta method on the log of the "
               "ratio of paired proportions (Agresti, Categorical Data Analysis, matched pairs): "
               "var = (fixed + broken) / (base failures * other failures); with no other failures the lower end is "
               "-1 and the upper end uses 0.5 added to every cell; undefined (null) when the base rate is 0")
MEAN_METHOD = ("paired bootstrap over scenes (scipy.stats.bootstrap, paired=True, BCa; percentile where BCa degenerates "
               "or past BCA_MAX_SCENES scenes) of the mean difference and of difference / base mean; a constant "
               "difference d gives (d, d)")


@dataclasses.dataclass(frozen=True)
class RateComparison:
    """A paired 0/1 outcome (1 = the scene fails) over the n scenes both sides define. fixed: base failed, other
    passed; broken: base passed, other failed. relative_change = other_rate / base_rate - 1 (None when base_rate
    is 0), relative_ci its 95 % interval (RATE_METHOD); mcnemar_p the exact two-sided McNemar p."""
    n: int
    base_rate: float | None
    other_rate: float | None
    difference: float | None  # other_rate - base_rate
    relative_change: float | None
    relative_ci: tuple[float, float] | None
    fixed: int
    broken: int
    both_failed: int
    both_passed: int
    mcnemar_p: float


@dataclasses.dataclass(frozen=True)
class MeanComparison:
    """A paired continuous metric (in its own units) over the n scenes where both sides are valid.
    difference = mean(other - base); relative_change = difference / base_mean (None when base_mean is 0); each with a
    95 % paired bootstrap interval (MEAN_METHOD); interval_method names how each interval was found."""
    n: int
    base_mean: float | None
    other_mean: float | None
    difference: float | None
    difference_ci: tuple[float, float] | None
    relative_change: float | None
    relative_ci: tuple[float, float] | None
    interval_method: str


def mcnemar_p(fixed: int, broken: int) -> float:
    """Exact two-sided McNemar p-value from the discordant counts; 1.0 when there are none."""
    if fixed + broken == 0:
        return 1.0
    return float(stats.binomtest(int(broken), int(fixed + broken), 0.5).pvalue)


def _ratio_interval(both: int, fixed: int, broken: int) -> tuple[float, float] | None:
    """95 % interval of other/base - 1 for paired proportions (RATE_METHOD)."""
    base_fail, other_fail = both + fixed, both + broken
    if base_fail == 0:
        return None
    z = float(stats.norm.ppf(0.5 + CONFIDENCE / 2))
    if other_fail == 0:  # the ratio's estimate is 0, its log undefined: bound the upper end with 0.5 per cell
        base_fail, other_fail, discordant = base_fail + 1.0, 1.0, fixed + broken + 1.0
        return -1.0, math.exp(math.log(other_fail / base_fail) + z * math.sqrt(discordant / base_fail)) - 1.0
    log_ratio = math.log(other_fail / base_fail)
    se = math.sqrt((fixed + broken) / (base_fail * other_fail))
    return math.exp(log_ratio - z * se) - 1.0, math.exp(log_ratio + z * se) - 1.0


def _masked(base, other, valid) -> tuple[np.ndarray, np.ndarray]:
    ok = slice(None) if valid is None else np.asarray(valid, bool)
    return np.asarray(base, float)[ok], np.asarray(other, float)[ok]  # (n,), (n,)


def paired_rate(base, other, valid=None) -> RateComparison:
    """Compare per-scene 0/1 outcomes base (n,) and other (n,), over the scenes where valid (n,) bool is set."""
    b, o = _masked(base, other, valid)
    if not (np.isin(b, (0.0, 1.0)).all() and np.isin(o, (0.0, 1.0)).all()):
        raise ValueError("a rate must be 0 or 1 per scene")
    b, o = b.astype(bool), o.astype(bool)
    n = len(b)
    both, fixed, broken = int((b & o).sum()), int((b & ~o).sum()), int((~b & o).sum())
    base_rate, other_rate = (float(b.mean()), float(o.mean())) if n else (None, None)
    relative = None if not base_rate else other_rate / base_rate - 1.0
    return RateComparison(n, base_rate, other_rate, None if n == 0 else other_rate - base_rate, relative,
                          _ratio_interval(both, fixed, broken), fixed, broken, both, n - both - fixed - broken,
                          mcnemar_p(fixed, broken))


_STATISTICS = {"difference": lambda b, o, axis=-1: np.mean(o - b, axis=axis),  # (...,) over resamples
               "relative": lambda b, o, axis=-1: np.mean(o - b, axis=axis) / np.mean(b, axis=axis)}


def _bootstrap(statistic, b: np.ndarray, o: np.ndarray, seed: int, resamples: int):
    """(95 % paired bootstrap interval, method) of statistic(b, o); (None, "undefined") where it is not finite."""
    batch = max(1, BOOTSTRAP_CHUNK // len(b))
    for method in ("BCa", "percentile") if len(b) <= BCA_MAX_SCENES else ("percentile",):
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            try:
                res = stats.bootstrap((b, o), statistic, paired=True, vectorized=True, n_resamples=resamples,
                                      batch=batch, confidence_level=CONFIDENCE, method=method,
                                      rng=np.random.default_rng(seed))
            except ValueError:
                continue
        lo, hi = (float(x) for x in res.confidence_interval)
        if math.isfinite(lo) and math.isfinite(hi):
            return (lo, hi), method
    return None, "undefined"


def paired_mean(base, other, valid=None, seed: int = 0, resamples: int = MIN_RESAMPLES) -> MeanComparison:
    """Compare per-scene values base (n,) and other (n,) over the scenes where valid (n,) bool is set.

    Each bootstrap draws from a fresh np.random.default_rng(seed), so both intervals use the same resamples.
    """
    b, o = _masked(base, other, valid)
    n = len(b)
    if n == 0:
        return MeanComparison(0, None, None, None, None, None, None, "undefined")
    d = o - b
    base_mean, diff = float(b.mean()), float(d.mean())
    relative = diff / base_mean if base_mean != 0 else None
    if np.ptp(d) == 0:  # every scene moved by the same amount: no sampling spread in the difference
        diff_ci, diff_method = (diff, diff), "exact"
    else:
        diff_ci, diff_method = _bootstrap(_STATISTICS["difference"], b, o, seed, resamples)
    if relative is None:
        rel_ci, rel_method = None, "undefined"
    elif diff == 0 and diff_method == "exact":
        rel_ci, rel_method = (0.0, 0.0), "exact"
    else:
        rel_ci, rel_method = _bootstrap(_STATISTICS["relative"], b, o, seed, resamples)
    method = diff_method if diff_method == rel_method else f"difference {diff_method}, relative {rel_method}"
    return MeanComparison(n, base_mean, float(o.mean()), diff, diff_ci, relative, rel_ci, method)
