"""`python -m sim.scenes` run as a real subprocess on TFRecord shards written by the test."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.scenes.womd import SceneDataset, write_scenes
from test_womd import random_scene

ROOT = Path(__file__).resolve().parents[3]


def run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "sim.scenes", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scenes")
    rng = np.random.default_rng(11)
    write_scenes(out / "scenes.tfrecord-00000-of-00002",
                 [random_scene(rng, num_tracks=3 + i, scenario_id=f"a{i}") for i in range(3)])
    write_scenes(out / "scenes.tfrecord-00001-of-00002",
                 [random_scene(rng, num_tracks=2, num_steps=30, scenario_id="b0")])
    return out


def test_info_json_lists_every_scene(shards):
    res = run("info", str(shards / "scenes.tfrecord-*"), "--json")
    assert res.returncode == 0, res.stderr
    rows = json.loads(res.stdout)
    assert [r["scenario_id"] for r in rows] == ["a0", "a1", "a2", "b0"]
    assert [r["num_tracks"] for r in rows] == [3, 4, 5, 2]
    assert [r["num_steps"] for r in rows] == [91, 91, 91, 30]
    scenes = list(SceneDataset(shards))
    for r, s in zip(rows, scenes):
        assert set(r) == {"scenario_id", "num_tracks", "num_map_features", "sdc_track_index", "num_steps",
                          "current_time_index"}
        assert r["num_map_features"] == len(s.roadgraph.features) == 22
        assert r["sdc_track_index"] == s.sdc_index and r["current_time_index"] == 10


def test_info_table_and_errors(shards, tmp_path):
    res = run("info", str(shards))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert lines[0].split()[:2] == ["#", "scenario_id"] and len(lines) == 6
    assert lines[-1] == "total: 4 scenes, 14 tracks, 88 map features in 2 files"
    missing = run("info", str(tmp_path / "nothing-*"))
    assert missing.returncode == 2 and "no scene files match" in missing.stderr
    assert "Traceback" not in missing.stderr
    unknown = run("info", str(shards), "--set", "data.no_such_key=1")
    assert unknown.returncode == 2 and "data.no_such_key" in unknown.stderr
    # A corrupted shard: a clear error naming the file and the record's offset, no traceback.
    bad = tmp_path / "bad.tfrecord"
    raw = bytearray((shards / "scenes.tfrecord-00000-of-00002").read_bytes())
    offset = SceneDataset(shards).record(1)[1]
    raw[offset + 40] ^= 0xFF
    bad.write_bytes(bytes(raw))
    res = run("info", str(bad), "--json")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert f"{bad}: record at byte offset {offset}: bad data CRC" in res.stderr
    skipped = run("info", str(bad), "--skip-bad")
    assert skipped.returncode == 0 and "(1 bad records skipped)" in skipped.stdout


def test_help_on_every_command():
    for command in ("info", "render", "prompt"):
        res = run(command, "--help")
        assert res.returncode == 0 and "--config" in res.stdout and "--set" in res.stdout


def test_render_and_prompt_match_the_library(shards, tmp_path):
    raster = pytest.importorskip("magnified.inputs.raster")
    prompt = pytest.importorskip("magnified.inputs.prompt")
    import cv2

    from magnified.config import load_config

    cfg = load_config(None)
    scene = SceneDataset(shards)[2]
    png = tmp_path / "bev" / "scene2.png"
    res = run("render", str(shards), "--index", "2", "--out", str(png))
    assert res.returncode == 0, res.stderr
    expected = raster.render(scene, cfg.raster)
    assert np.array_equal(cv2.imread(str(png))[..., ::-1], expected)  # RGB order kept
    res = run("prompt", str(shards), "--index", "-2")  # -2 is scene 2 of 4
    assert res.returncode == 0, res.stderr
    assert res.stdout.rstrip("\n") == prompt.build_prompt(scene, cfg.prompt)
    out_of_range = run("prompt", str(shards), "--index", "4")
    assert out_of_range.returncode == 2 and "out of range" in out_of_range.stderr
