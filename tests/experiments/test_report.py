"""The demo report: its header (decoding, re-plan period, time), tables, RLFT-vs-SFT lines and plots."""
from __future__ import annotations

from experiments.report import decoding, replan_period


def test_decoding_reads_the_evaluation_config():
    assert decoding({"config": {"eval": {"greedy": True, "median": True}}}) == "median decoding"
    assert decoding({"config": {"eval": {"greedy": True}}}) == "greedy (argmax) decoding"  # before eval.median
    assert decoding({"config": {"eval": {"greedy": False}, "rl": {"temperature": 0.7}}}) == "sampled at temperature 0.7"


def test_replan_period_reads_the_evaluation_config():
    assert replan_period({"config": {"eval": {"replan_every": 10}, "trajectory": {"sim_hz": 10.0}}}) == "1 s"
    assert replan_period({"config": {"eval": {"replan_every": 5}, "trajectory": {"sim_hz": 10.0}}}) == "0.5 s"
    assert replan_period({"config": {"eval": {"replan_every": 80}, "trajectory": {"sim_hz": 20.0}}}) == "4 s"


def _metrics(ade, overlap, offroad, closed_overlap):
    loop = {"ade_3s": ade / 3, "ade_5s": ade / 2, "ade_8s": ade, "fde_3s": ade, "fde_5s": ade, "fde_8s": 2 * ade,
            "overlap_rate": overlap, "overlap_count": 2 * overlap, "offroad_rate": offroad, "route_progress": 0.95,
            "parse_failure_rate": 0.0}
    return {"config": {"eval": {"greedy": True, "median": True, "replan_every": 10}, "trajectory": {"sim_hz": 10.0}},
            "num_scenes": 500, "open_loop": loop, "closed_loop": {**loop, "overlap_rate": closed_overlap},
            "compounding": {"log_divergence_by_time": [0.1, 0.4, None], "open_loop_error_by_time": [0.1, 0.3, 0.5]}}


def test_demo_report_renders_tables_changes_and_plots(tmp_path):
    import json

    from experiments.report import demo_report

    for name, m in {"constant_velocity": _metrics(9.0, 0.47, 0.18, 0.47), "sft": _metrics(2.0, 0.12, 0.10, 0.30),
                    "rlft": _metrics(2.1, 0.09, 0.08, 0.30)}.items():
        (tmp_path / "eval" / name).mkdir(parents=True)
        (tmp_path / "eval" / name / "metrics.json").write_text(json.dumps(m))
    text = demo_report(tmp_path, elapsed_s=1032.0).read_text()
    assert "median decoding, 500 eval scenes. Closed loop re-plans every 1 s." in text
    assert "Total time: 17.2 min" in text
    assert "## Planning, open loop" in text and "## Planning, closed loop" in text
    assert "| RLFT | 2.100 | 0.090 | 0.180 | 0.080 | 0.950 |" in text
    assert "RLFT vs SFT (open loop): ADE@8s [m] +5.0%, Overlap Rate -25.0%" in text
    assert "RLFT vs SFT (closed loop): ADE@8s [m] +5.0%, Overlap Rate +0.0%" in text
    assert "| constant velocity | 3.000 | 4.500 | 9.000 |" in text  # imitation table
    assert (tmp_path / "planning.png").stat().st_size > 0 and (tmp_path / "compounding.png").stat().st_size > 0
