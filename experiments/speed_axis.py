"""How much of RLFT's change in the rates is driving less far? A fit across runs.

`python -m experiments.speed_axis BASE OTHER...` compares each OTHER eval directory with BASE (paired, as
`python -m sim.compare` does) and fits each open-loop rate's relative change on route progress's relative change,
across the runs, by ordinary least squares: the intercept is the change a run would show at BASE's route progress,
the slope what each 1 % of route progress buys. Driving less far alone lowers both rates here (docs/notebook.md,
"Driving less far"), so a setting learns to avoid only where its intercept is below 0.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from magnified.errors import add_debug_flag, run_command
from sim.compare import CompareError, compare_dirs

RATES = ("overlap_rate", "offroad_rate")
PROGRESS = "route_progress"


@dataclass(frozen=True)
class Fit:
    """rate change = intercept + slope * progress change (relative changes), with 95 % intervals; R², runs."""
    intercept: float
    intercept_ci: tuple[float, float]
    slope: float
    slope_ci: tuple[float, float]
    r2: float
    runs: int


def ols(x: np.ndarray, y: np.ndarray) -> Fit:
    """y on x with an intercept; needs 3 runs or more and some spread in x."""
    if len(x) < 3 or np.ptp(x) == 0:
        raise ValueError(f"a fit needs 3 runs or more with different route progress, not {len(x)}")
    design = np.stack([np.ones_like(x), x], 1)
    beta = np.linalg.lstsq(design, y, rcond=None)[0]
    resid = y - design @ beta
    dof = len(y) - 2
    se = np.sqrt(np.diag(float(resid @ resid) / dof * np.linalg.inv(design.T @ design))) if dof else np.full(2, np.inf)
    t = stats.t.ppf(0.975, dof) if dof else np.inf
    total = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float(resid @ resid) / total if total > 0 else float("nan")
    ci = lambda i: (float(beta[i] - t * se[i]), float(beta[i] + t * se[i]))  # noqa: E731
    return Fit(float(beta[0]), ci(0), float(beta[1]), ci(1), r2, len(y))


def changes(base: Path, others: list[Path]) -> dict[str, np.ndarray]:
    """Each OTHER's open-loop relative change against BASE, for RATES and PROGRESS: key -> (runs,)."""
    out = {k: [] for k in RATES + (PROGRESS,)}
    for other in others:
        c = compare_dirs(base, other)
        for k in RATES:
            out[k].append(c.rates["open_loop"][k].relative_change)
        out[PROGRESS].append(c.continuous["open_loop"][PROGRESS].relative_change)
    return {k: np.asarray(v, float) for k, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.speed_axis", description=__doc__.splitlines()[0])
    p.add_argument("base", type=Path, help="the baseline eval directory, e.g. SFT's (sim.closed_loop_eval's output)")
    p.add_argument("others", type=Path, nargs="+", help="eval directories of the runs, on the same scenes")
    add_debug_flag(p)
    args = p.parse_args(argv)
    try:
        d = changes(args.base, args.others)
        fits = {k: ols(d[PROGRESS], d[k]) for k in RATES}
    except (CompareError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for i, other in enumerate(args.others):
        print(f"{other}: " + ", ".join(f"{k} {100 * d[k][i]:+.1f} %" for k in RATES + (PROGRESS,)))
    for k, f in fits.items():
        print(f"{k}: at unchanged route progress {100 * f.intercept:+.1f} % [{100 * f.intercept_ci[0]:+.1f}, "
              f"{100 * f.intercept_ci[1]:+.1f}]; per 1 % less route progress {-f.slope:+.2f} % "
              f"[{-f.slope_ci[1]:+.2f}, {-f.slope_ci[0]:+.2f}]; R² {f.r2:.2f}, {f.runs} runs")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
