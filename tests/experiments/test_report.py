"""The demo report: its header (decoding, re-plan period, time), tables, RLFT-vs-SFT lines and plots."""
from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.report import decoding, demo_report, replan_period
from sim import compare
from magnified.rl.trend import run_trend
from tests.fixtures import EVAL_KEYS, costed_rollout, eval_lines, write_archive, write_eval


def test_decoding_reads_the_evaluation_config():
    assert decoding({"config": {"eval": {"greedy": True, "median": True}}}) == "median decoding"
    assert decoding({"config": {"eval": {"greedy": True}}}) == "greedy (argmax) decoding"  # before eval.median
    assert decoding({"config": {"eval": {"greedy": False}, "rl": {"temperature": 0.7}}}) == "sampled at temperature 0.7"


def test_replan_period_reads_the_evaluation_config():
    assert replan_period({"config": {"eval": {"replan_every": 10}, "trajectory": {"sim_hz": 10.0}}}) == "1 s"
    assert replan_period({"config": {"eval": {"replan_every": 5}, "trajectory": {"sim_hz": 10.0}}}) == "0.5 s"
    assert replan_period({"config": {"eval": {"replan_every": 80}, "trajectory": {"sim_hz": 20.0}}}) == "4 s"


def _eval(directory, overlap, offroad, ade, replan_every):
    """An eval directory with real per-scene lines and the metrics.json closed_loop_eval would aggregate."""
    lines = eval_lines(overlap, offroad, ade)
    write_eval(directory, lines)
    recs = [x["open_loop"] for x in lines]
    loop = {k: float(np.mean([r[k] for r in recs])) for k in EVAL_KEYS}
    m = {"config": {"eval": {"greedy": True, "median": True, "replan_every": replan_every}, "trajectory": {"sim_hz": 10.0}},
         "num_scenes": len(lines), "open_loop": loop, "closed_loop": loop,
         "compounding": {"log_divergence_by_time": [0.1, 0.4, None], "open_loop_error_by_time": [0.1, 0.3, 0.5]}}
    (directory / "metrics.json").write_text(json.dumps(m))


def test_demo_report_judges_rlft_against_sft_and_the_control(tmp_path):
    """The report's claim lines carry the paired intervals and p-values sim.compare computes, and the verdict."""
    n = 400
    base = np.zeros(n)
    base[:60] = 1  # SFT fails 60 scenes
    rlft = base.copy()
    rlft[:40] = 0  # RLFT fixes 40 of them and breaks 5 new ones
    rlft[100:105] = 1
    control = base.copy()
    control[:6], control[200:204] = 0, 1
    ade = np.linspace(2.0, 3.0, n)
    policies = {"constant_velocity": (np.ones(n), np.ones(n), 4 * ade), "sft": (base, base, ade),
                "rlft": (rlft, rlft, ade * 1.01), "control": (control, control, ade), "sft_slowed": (rlft, base, ade)}
    for name, (ov, off, a) in policies.items():
        _eval(tmp_path / "eval" / "open" / name, ov, off, a, 80)
        if name not in ("control", "sft_slowed"):
            _eval(tmp_path / "eval" / "closed" / name, ov, off, a, 10)
    write_archive(tmp_path / "rlft", [costed_rollout(v, g, overlap=(v < 5) == (g % 2 == 0)) for v in range(10)
                                      for g in range(20)])  # overlap 0.5 throughout: RLFT's samples do not improve
    text = demo_report(tmp_path, elapsed_s=1032.0).read_text()
    assert "median decoding; 400 eval scenes open loop, 400 closed loop re-planning every 1 s" in text
    assert "Total time: 17.2 min" in text and "## Planning, open loop" in text and "## Planning, closed loop" in text
    expected = compare.compare_dirs(tmp_path / "eval" / "open" / "sft", tmp_path / "eval" / "open" / "rlft")
    r = expected.rates["open_loop"]["overlap_rate"]
    assert (r.fixed, r.broken) == (40, 5)
    line = next(x for x in text.splitlines() if x.startswith("- RLFT vs SFT, open loop"))
    assert f"overlap rate 0.150 → 0.062 ({100 * r.relative_change:+.1f} %" in line
    assert f"40 fixed, 5 newly failing; McNemar p = {r.mcnemar_p:.2g}" in line and "→ **holds**" in line
    control_line = next(x for x in text.splitlines() if x.startswith("- RLFT vs the shuffled-reward control, open"))
    assert "→ **holds**" in control_line
    sham = next(x for x in text.splitlines() if x.startswith("- the control vs SFT, open loop"))
    assert "**not shown**" in sham and "does not fall with p < 0.05" in sham
    assert any(x.startswith("- RLFT vs SFT, closed loop") for x in text.splitlines())
    slowed = next(x for x in text.splitlines() if x.startswith("- RLFT vs SFT driven as far, open loop"))
    assert "**not shown**" in slowed, "SFT driven less far fails the same scenes' overlap: RLFT adds nothing there"
    assert not any(x.startswith("- RLFT vs SFT driven as far, closed loop") for x in text.splitlines())
    trend = next(x for x in text.splitlines() if x.startswith("- RLFT, 200 groups of plans, versions 0..9"))
    assert "overlap rate 0.500 → 0.500 (+0.000" in trend and (tmp_path / "rlft" / "trend.json").exists()
    assert run_trend(tmp_path / "rlft")["units"] == 200 and "- the shuffled-reward control," not in text, \
        "cached; a run without an archive has no line"
    # what the report says is what `python -m sim.compare` writes and prints
    saved = json.loads((tmp_path / "eval" / "open" / "rlft" / "vs_sft" / "compare.json").read_text())
    assert saved["rates"]["open_loop"]["overlap_rate"]["mcnemar_p"] == pytest.approx(r.mcnemar_p)
    assert saved["verdict"] == "holds"
    assert (tmp_path / "planning.png").stat().st_size > 0 and (tmp_path / "compounding.png").stat().st_size > 0
