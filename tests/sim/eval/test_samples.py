"""Sampled-plan summaries: the per-scene means' averages and the best-of-K bound."""
from __future__ import annotations

import numpy as np
import pytest

from sim.eval.results import SceneResult
from sim.eval.samples import aggregate_samples


def _result(i: int, overlap: float, offroad: float) -> SceneResult:
    none = np.zeros(0)
    return SceneResult(index=i, scenario_id=f"s{i}", open_loop={}, closed_loop={}, open_loop_error=none,
                       open_loop_error_valid=none, log_divergence=none, log_divergence_valid=none, num_replans=1,
                       overlap_by_step=none, offroad_by_step=none, time_index=10, samples={"k": 4, "overlap_rate": overlap, "offroad_rate": offroad, "overlap_count": 0.0,
                                "ade_8s": 1.0, "parse_failure_rate": 0.0})


def test_best_of_k_counts_the_scenes_where_every_sample_fails():
    rows = [_result(0, 1.0, 0.25), _result(1, 0.75, 1.0), _result(2, 1.0, 1.0), _result(3, 0.0, 0.0)]
    m = aggregate_samples(rows)
    assert m["overlap_rate"] == pytest.approx(0.6875) and m["offroad_rate"] == pytest.approx(0.5625)
    assert m["best_of_k_overlap_rate"] == pytest.approx(0.5)  # scenes 0 and 2: no sample is free of overlap
    assert m["best_of_k_offroad_rate"] == pytest.approx(0.5)  # scenes 1 and 2
    assert aggregate_samples([]) is None
