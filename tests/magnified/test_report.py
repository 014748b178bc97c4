"""The demo report says how the plans it scores were decoded."""
from __future__ import annotations

from magnified.report import decoding, replan_period


def test_decoding_reads_the_evaluation_config():
    assert decoding({"config": {"eval": {"greedy": True, "median": True}}}) == "median decoding"
    assert decoding({"config": {"eval": {"greedy": True}}}) == "greedy (argmax) decoding"  # before eval.median
    assert decoding({"config": {"eval": {"greedy": False}, "rl": {"temperature": 0.7}}}) == "sampled at temperature 0.7"


def test_replan_period_reads_the_evaluation_config():
    assert replan_period({"config": {"eval": {"replan_every": 10}, "trajectory": {"sim_hz": 10.0}}}) == "1 s"
    assert replan_period({"config": {"eval": {"replan_every": 5}, "trajectory": {"sim_hz": 10.0}}}) == "0.5 s"
    assert replan_period({"config": {"eval": {"replan_every": 80}, "trajectory": {"sim_hz": 20.0}}}) == "4 s"
