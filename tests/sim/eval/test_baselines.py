"""sim.eval.baselines: the evaluation policies and the driven-less-far control (eval.progress_scale)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from magnified.config import load_config
from sim import closed_loop_eval
from sim.eval.baselines import ConstantVelocityPlanner, ProgressScaled, along_path, make_planner, matching_share
from sim.scenes.womd import write_scenes
from tests.fixtures import lead_braking_scene


def test_along_path_keeps_the_path_and_scales_the_arc_length():
    l_shape = np.array([[10.0, 0.0], [10.0, 10.0], [10.0, 20.0]])  # 10 m ahead, then 20 m to the left
    np.testing.assert_allclose(along_path(l_shape, 0.5), [[5.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    np.testing.assert_allclose(along_path(l_shape, 1.0), l_shape)
    stopped = np.array([[2.0, 0.0], [2.0, 0.0], [2.0, 0.0]])  # a zero-length step stays put
    np.testing.assert_allclose(along_path(stopped, 0.5), [[1.0, 0.0]] * 3)


def test_progress_scale_wraps_any_planner_and_refuses_a_share_past_one():
    cfg = load_config(None, ["eval.progress_scale=0.5"])
    planner = make_planner("constant_velocity", cfg)
    assert isinstance(planner, ProgressScaled) and not planner.uses_log
    (full,), (half,) = ConstantVelocityPlanner(cfg).plan([lead_braking_scene()]), planner.plan([lead_braking_scene()])
    np.testing.assert_allclose(half.xy, 0.5 * full.xy)  # a straight plan: half of each waypoint's distance
    assert isinstance(make_planner("constant_velocity", load_config()), ConstantVelocityPlanner)  # 1: off
    with pytest.raises(ValueError, match="progress_scale"):
        ProgressScaled(planner, 1.5)


def test_the_cli_drives_the_same_plans_less_far(tmp_path):
    scenes = tmp_path / "scenes"
    write_scenes(scenes / "scenes.tfrecord-00000-of-00001", [lead_braking_scene()])
    progress = {}
    for share in (1.0, 0.5):
        out = tmp_path / f"eval_{share}"
        assert closed_loop_eval.main(["--policy", "constant_velocity", "--scenes", str(scenes), "--out", str(out),
                                      "--progress-scale", str(share)]) == 0
        m = json.loads((out / "metrics.json").read_text())
        assert m["config"]["eval"]["progress_scale"] == share
        progress[share] = m["open_loop"]["route_progress"]
    assert progress[0.5] == pytest.approx(0.5 * progress[1.0], rel=0.05)
    with pytest.raises(NotImplementedError, match="--samples"):
        closed_loop_eval.run("constant_velocity", str(scenes), load_config(None, ["eval.progress_scale=0.5",
                                                                                  "eval.samples=2"]), progress=False)


def test_matching_share_is_the_route_progress_ratio_at_most_one(tmp_path):
    for name, progress in (("sft", 0.97), ("rlft", 0.9409), ("fast", 1.1)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(json.dumps({"open_loop": {"route_progress": progress}}))
    assert matching_share(tmp_path / "sft", tmp_path / "rlft") == pytest.approx(0.97)
    assert matching_share(tmp_path / "sft", tmp_path / "fast") == 1.0
    with pytest.raises(ValueError, match="metrics.json"):
        matching_share(tmp_path / "sft", tmp_path / "missing")
