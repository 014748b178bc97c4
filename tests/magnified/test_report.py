"""The demo report says how the plans it scores were decoded."""
from __future__ import annotations

from magnified.report import decoding


def test_decoding_reads_the_evaluation_config():
    assert decoding({"config": {"eval": {"greedy": True, "median": True}}}) == "median decoding"
    assert decoding({"config": {"eval": {"greedy": True}}}) == "greedy (argmax) decoding"  # before eval.median
    assert decoding({"config": {"eval": {"greedy": False}, "rl": {"temperature": 0.7}}}) == "sampled at temperature 0.7"
