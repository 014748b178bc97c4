"""experiments.speed_axis: the fit of the rates' change on route progress's, across runs."""
from __future__ import annotations

import numpy as np
import pytest

from experiments import speed_axis
from tests.fixtures import metric_record, scene_line, write_eval


def test_ols_recovers_a_line_and_refuses_too_few_runs():
    x = np.array([-0.05, -0.02, 0.0, 0.03])
    fit = speed_axis.ols(x, 0.01 + 4.0 * x)
    assert fit.intercept == pytest.approx(0.01) and fit.slope == pytest.approx(4.0) and fit.r2 == pytest.approx(1.0)
    assert fit.intercept_ci[0] == pytest.approx(0.01, abs=1e-9) and fit.runs == 4
    with pytest.raises(ValueError, match="3 runs"):
        speed_axis.ols(x[:2], x[:2])


def _eval(directory, failing: int, progress: float, n: int = 200):
    lines = [scene_line(i, metric_record(overlap=i < failing, offroad=i < failing, route_progress=progress))
             for i in range(n)]
    return write_eval(directory, lines)


def test_runs_that_only_drive_less_far_fit_a_zero_intercept(tmp_path, capsys):
    base = _eval(tmp_path / "sft", 40, 1.0)
    # each run fails 4 fewer scenes of the 40 (-10 %) per 1 % less progress: nothing at unchanged progress
    runs = [_eval(tmp_path / f"run{i}", 40 - 4 * i, 1.0 - 0.01 * i) for i in range(4)]
    assert speed_axis.main([str(base), *map(str, runs)]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("overlap_rate: at unchanged route progress"))
    assert line.split()[5] in ("+0.0", "-0.0") and "per 1 % less route progress -10.00 %" in line
    assert speed_axis.main([str(base), str(runs[1])]) == 2 and "3 runs" in capsys.readouterr().err
