"""`python -m sim.closed_loop_eval` end to end: metrics.json per DESIGN.md, per-scene lines, plots, MP4 + MCAP."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sim import closed_loop_eval
from sim.scenes.womd import write_scenes
from magnified.errors import run_command
from tests.fixtures import AgentSpec, lead_braking_scene, scene_offroad_at, straight_road_scene

ROOT = Path(__file__).resolve().parents[2]
# DESIGN.md, "metrics.json": spelled out here so the test checks the contract, not the code's own list.
TOP_KEYS = {"config", "num_scenes", "open_loop", "closed_loop", "compounding"}
M_KEYS = {"ade_3s", "ade_5s", "ade_8s", "fde_3s", "fde_5s", "fde_8s", "overlap_rate", "overlap_count", "offroad_rate",
          "route_progress", "kinematic_infeasibility_rate", "parse_failure_rate"}
C_KEYS = {"log_divergence_by_time", "open_loop_error_by_time"}


@pytest.fixture(scope="module")
def scenes_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scenes")
    scenes = [lead_braking_scene(), straight_road_scene(agents=(AgentSpec(x=25.0, y=3.7, speed=8.0),), scenario_id="two"),
              scene_offroad_at(t=30)]
    write_scenes(d / "scenes.tfrecord-00000-of-00001", scenes)
    return d


def test_metrics_json_has_every_design_key(scenes_dir, tmp_path, capsys):
    out = tmp_path / "eval"
    rc = closed_loop_eval.main(["--policy", "log", "--scenes", str(scenes_dir), "--out", str(out),
                                "--replan-every", "10", "--agents", "idm", "--dynamics", "bicycle"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) == TOP_KEYS
    assert set(m["open_loop"]) == M_KEYS and set(m["closed_loop"]) == M_KEYS
    assert set(m["compounding"]) == C_KEYS
    assert m["num_scenes"] == 3
    assert m["config"]["eval"]["replan_every"] == 10 and m["config"]["eval"]["agents"] == "idm"
    assert m["config"]["eval"]["dynamics"] == "bicycle" and m["config"]["policy"] == "log"
    assert len(m["compounding"]["log_divergence_by_time"]) == 80
    assert m["closed_loop"]["ade_8s"] == pytest.approx(0.0, abs=1e-6)  # --policy log reports zero ADE
    lines = (out / "per_scene.jsonl").read_text().splitlines()
    assert [json.loads(x)["scenario_id"] for x in lines] == ["lead_braking", "two", "offroad_at_30"]
    for png in ("log_divergence.png", "metrics.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "closed loop" in capsys.readouterr().out


def test_cli_subprocess_writes_a_playable_mp4_and_a_foxglove_mcap(scenes_dir, tmp_path):
    import imageio.v2 as imageio
    from mcap.reader import make_reader

    from magnified.io.foxglove import classes_from_schema

    out = tmp_path / "eval"
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "sim.closed_loop_eval", "--policy", "constant_velocity",
                           "--scenes", str(scenes_dir), "--out", str(out), "--replan-every", "5", "--video", "1",
                           "--num-scenes", "2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "metrics.json").read_text())["num_scenes"] == 2
    (mp4,) = sorted((out / "videos").glob("*.mp4"))
    frames = [f for f in imageio.get_reader(mp4)]
    assert len(frames) == 81 and frames[0].shape == (512, 512, 3)
    assert frames[40].std() > 0 and not np.array_equal(frames[0], frames[80])  # it moves
    (mcap,) = sorted((out / "videos").glob("*.mcap"))
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
        assert counts == {"/bev": 81, "/plan": 81}
        for schema, channel, message in reader.iter_messages(topics=["/plan"]):
            update = classes_from_schema(schema.data)[schema.name].FromString(message.data)
            assert {e.id for e in update.entities} == {"ego", "plan", "executed", "log", "agents"}
            break


def test_without_a_checkpoint_it_says_how_to_make_one(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert run_command(closed_loop_eval.main, []) == 2
    assert "python -m learner --stage rlft" in capsys.readouterr().err


def test_unknown_policy_is_a_clear_error(scenes_dir, tmp_path, capsys):
    rc = run_command(closed_loop_eval.main, ["--policy", str(tmp_path / "nope"), "--scenes", str(scenes_dir), "--out",
                                             str(tmp_path)])
    assert rc == 2 and "neither one of log, constant_velocity" in capsys.readouterr().err


def test_checkpoint_policy_evaluates_end_to_end(scenes_dir, tmp_path):
    torch = pytest.importorskip("torch")
    from magnified.io.checkpoint import checkpoint_dir, save_checkpoint
    from magnified.config import load_config
    from magnified.policy.registry import build_policy
    from magnified.inputs.tokenizer import build_tokenizer

    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "tiny.toml")
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    ckpt = save_checkpoint(checkpoint_dir(tmp_path / "run", 1), build_policy(cfg, tok, device="cpu"), tok, cfg, {"step": 1})
    out = tmp_path / "eval"
    rc = closed_loop_eval.main(["--policy", str(ckpt), "--scenes", str(scenes_dir), "--out", str(out),
                                "--replan-every", "40", "--num-scenes", "2", "--config", str(ROOT / "configs" / "tiny.toml")])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["num_scenes"] == 2 and set(m["closed_loop"]) == M_KEYS
    assert 0.0 <= m["closed_loop"]["parse_failure_rate"] <= 1.0  # an untrained model: whatever it writes is scored


def test_samples_score_sampled_plans_and_compare_reads_them(scenes_dir, tmp_path):
    """--samples K writes each scene's means over K sampled plans; sim.compare pairs them; a baseline refuses."""
    from magnified.config import load_config
    from magnified.inputs.tokenizer import build_tokenizer
    from magnified.io.checkpoint import checkpoint_dir, save_checkpoint
    from magnified.policy.registry import build_policy
    from sim import compare

    tiny = str(ROOT / "configs" / "tiny.toml")
    cfg = load_config(tiny)
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    ckpt = save_checkpoint(checkpoint_dir(tmp_path / "run", 1), build_policy(cfg, tok, device="cpu"), tok, cfg, {"step": 1})
    args = ["--policy", str(ckpt), "--scenes", str(scenes_dir), "--replan-every", "80", "--num-scenes", "3",
            "--config", tiny, "--samples", "3"]
    for name, seed in (("a", "0"), ("b", "1")):
        assert closed_loop_eval.main(args + ["--out", str(tmp_path / name), "--seed", seed]) == 0
    lines = [json.loads(x) for x in (tmp_path / "a" / "per_scene.jsonl").read_text().splitlines()]
    assert len(lines) == 3 and all(x["samples"]["k"] == 3 and x["time_index"] == 10 for x in lines)
    assert all(0.0 <= x["samples"]["overlap_rate"] <= 1.0 for x in lines)
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["samples"]["k"] == 3 and m["samples"]["num_scenes"] == 3
    c = compare.compare_dirs(tmp_path / "a", tmp_path / "b")
    assert "samples_open_loop" in c.continuous and c.continuous["samples_open_loop"]["overlap_rate"].n == 3
    assert closed_loop_eval.main(["--policy", "constant_velocity", "--scenes", str(scenes_dir), "--num-scenes", "1",
                                  "--out", str(tmp_path / "cv"), "--samples", "2"]) == 2
