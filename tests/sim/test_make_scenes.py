"""`python -m sim.make_scenes`: byte-identical shards per seed, shard naming, the default splits, clear errors."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sim.make_scenes import SCENE_SOURCES, main, shard_paths
from sim.scenes.womd import iter_scenes

ROOT = Path(__file__).resolve().parents[2]


def run_make_scenes(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONHASHSEED="0")
    return subprocess.run([sys.executable, "-m", "sim.make_scenes", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


def shards(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_same_seed_same_bytes_in_separate_processes(tmp_path):
    common = ("--num-scenes", "7", "--set", "data.scenes_per_shard=3")
    a = run_make_scenes("--out", str(tmp_path / "a"), "--seed", "5", *common)
    b = run_make_scenes("--out", str(tmp_path / "b"), "--seed", "5", *common)
    c = run_make_scenes("--out", str(tmp_path / "c"), "--seed", "6", *common)
    for r in (a, b, c):
        assert r.returncode == 0, r.stderr
    assert "wrote 7 synthetic scenes (seed 5)" in a.stdout
    first = shards(tmp_path / "a")
    assert list(first) == [f"scenes.tfrecord-0000{k}-of-00003" for k in range(3)]
    assert first == shards(tmp_path / "b")
    other = shards(tmp_path / "c")
    assert list(other) == list(first) and all(other[k] != first[k] for k in first)
    scenes = list(iter_scenes(str(tmp_path / "a" / "*")))
    assert len(scenes) == 7 and all(s.num_steps == 91 and s.current_time_index == 10 for s in scenes)
    assert [s.scenario_id.rsplit("-", 1)[1] for s in scenes] == [f"{i:06d}" for i in range(7)]


def test_no_arguments_writes_the_configured_train_and_eval_splits(tmp_path, capsys):
    train, evals = tmp_path / "train", tmp_path / "eval"
    rc = main(["--set", f"data.train_dir={train}", "--set", f"data.eval_dir={evals}", "--set", "data.seed=2",
               "--set", "data.num_train_scenes=3", "--set", "data.num_eval_scenes=2", "--set", "data.scenes_per_shard=2"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "seed 2)" in out and "seed 1000005)" in out
    assert sorted(p.name for p in train.iterdir()) == ["scenes.tfrecord-00000-of-00002", "scenes.tfrecord-00001-of-00002"]
    ids = [s.scenario_id for s in iter_scenes(str(evals / "*"))]
    assert len(ids) == 2 and all("-s1000005-" in i for i in ids)
    # One process after the other writes the same bytes as the two side by side.
    one = tmp_path / "one"
    assert main(["--set", f"data.train_dir={one / 'train'}", "--set", f"data.eval_dir={one / 'eval'}", "--set",
                 "data.seed=2", "--set", "data.num_train_scenes=3", "--set", "data.num_eval_scenes=2", "--set",
                 "data.scenes_per_shard=2", "--workers", "1"]) == 0
    for split in ("train", "eval"):
        for shard in sorted((tmp_path / split).iterdir()):
            assert (one / split / shard.name).read_bytes() == shard.read_bytes(), shard.name
    # A rerun with another shard count replaces the old shards instead of mixing with them.
    assert main(["--out", str(train), "--num-scenes", "3", "--seed", "2", "--set", "data.scenes_per_shard=5"]) == 0
    assert [p.name for p in train.iterdir()] == ["scenes.tfrecord-00000-of-00001"]
    assert len(list(iter_scenes(str(train)))) == 3


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "x"), "--num-scenes", "0"]) == 2
    assert "--num-scenes must be >= 1" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--num-scenes", "2", "--set", "data.source=womd"]) == 2
    assert "unknown scene source 'womd'" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "--set", "data.nope=1"]) == 2
    assert "data.nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--source", "carla"])


def test_shard_paths_and_sources():
    assert [p.name for p in shard_paths("d", 5, 2)] == [f"scenes.tfrecord-0000{k}-of-00003" for k in range(3)]
    assert [p.name for p in shard_paths("d", 4, 2)] == ["scenes.tfrecord-00000-of-00002", "scenes.tfrecord-00001-of-00002"]
    assert set(SCENE_SOURCES) == {"synthetic", "highway"}
