"""The SFT stage on configs/tiny.toml: schedule, data order, loss goes down, resume after kill -9."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from learner.__main__ import main as learner_main
from learner.sft import SFTData, lr_at, train_sft
from magnified.io.checkpoint import latest_checkpoint, read_state
from magnified.policy.loading import load_checkpoint
from magnified.config import load_config
from magnified.inputs.example import collate, make_example
from magnified.policy.base import sft_loss
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer
from sim.scenes.womd import SceneDataset
from magnified.errors import run_command

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "configs" / "tiny.toml")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def one_thread(monkeypatch):
    """In-process runs use one BLAS thread, as the subprocesses do, so their weights compare."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Train and eval splits written by the real generator (python -m sim.make_scenes) into a tmp dir."""
    root = tmp_path_factory.mktemp("scenes")
    for split, n, seed in (("train", 24, 0), ("eval", 6, 1)):
        subprocess.run([sys.executable, "-m", "sim.make_scenes", "--config", TINY, "--out", str(root / split),
                        "--num-scenes", str(n), "--seed", str(seed)], check=True, env=ENV, cwd=root,
                       capture_output=True, timeout=120)
    return str(root / "train" / "*"), str(root / "eval" / "*")


def sft_cli(scenes, out, *extra):
    return [sys.executable, "-m", "learner", "--stage", "sft", "--config", TINY, "--scenes", scenes[0],
            "--eval-scenes", scenes[1], "--out", str(out), *extra]


def test_lr_schedule():
    sft = load_config(overrides=["sft.lr_peak=0.01", "sft.warmup_steps=10", "sft.decay_scale_steps=10"]).sft
    assert lr_at(1, sft) == pytest.approx(0.001)
    assert lr_at(5, sft) == pytest.approx(0.005)
    assert lr_at(10, sft) == pytest.approx(0.01)
    assert lr_at(40, sft) == pytest.approx(0.01 * 0.5)  # sqrt(10 / 40)
    assert lr_at(1000, sft) == pytest.approx(0.001)


def test_data_order_is_seeded_and_covers_each_epoch(scenes):
    cfg = load_config(TINY)
    data = SFTData(SceneDataset(scenes[0]), cfg, build_tokenizer(cfg.tokenizer))
    n = data.num_scenes
    first = [data.scene_index(p) for p in range(n)]
    second = [data.scene_index(p) for p in range(n, 2 * n)]
    assert sorted(first) == sorted(second) == list(range(n)) and first != second
    again = SFTData(SceneDataset(scenes[0]), cfg, build_tokenizer(cfg.tokenizer))
    assert [again.scene_index(p) for p in range(2 * n - 1, -1, -1)] == (first + second)[::-1]
    assert data[5].scenario_id == again[5].scenario_id


def test_example_cache_returns_the_made_examples_within_its_cap(scenes):
    cfg = load_config(TINY)
    tok = build_tokenizer(cfg.tokenizer)
    plain = SFTData(SceneDataset(scenes[0]), load_config(TINY, ["sft.cache_mb=0"]), tok)
    cached = SFTData(SceneDataset(scenes[0]), cfg, tok)
    n = cached.num_scenes
    for p in list(range(n)) + list(range(n, 2 * n)):
        a, b = plain[p], cached[p]
        assert a.scenario_id == b.scenario_id and np.array_equal(a.raster, b.raster)
        assert np.array_equal(a.prompt_ids, b.prompt_ids) and np.array_equal(a.target_ids, b.target_ids)
    assert len(cached._cache) == n and not plain._cache
    later = next(p for p in range(2 * n, 3 * n) if cached.scene_index(p) == cached.scene_index(0))
    assert cached[later] is cached[0]  # the same scene in a later epoch is served from the cache
    one = max(e.raster.nbytes for e in cached._cache.values()) + 4096
    capped = SFTData(SceneDataset(scenes[0]), cfg, tok)
    capped._cache_bytes = cfg.sft.cache_mb * 2 ** 20 - one  # room for exactly one more example
    for p in range(n):
        capped[p]
    assert len(capped._cache) == 1


def fixed_batch_loss(policy, cfg, tok, glob):
    ds = SceneDataset(glob)
    b = {k: torch.from_numpy(v) for k, v in collate([make_example(ds[i], cfg, tok) for i in range(8)], tok.pad_id).items()}
    with torch.no_grad():
        out = policy(b["images"], b["prompt_ids"], b["prompt_mask"], b["target_ids"], constrained=False)
    return float(sft_loss(out.logits, b["target_ids"], b["target_mask"]))


def test_tiny_sft_lowers_loss_and_writes_everything(scenes, tmp_path):
    cfg = load_config(TINY, ["sft.steps=10", "sft.eval_every=5", "sft.ckpt_every=5"])
    result = train_sft(cfg, scenes[0], tmp_path / "run", eval_glob=scenes[1], progress=False)
    assert result.step == 10 and len(result.losses) == 10 and all(np.isfinite(result.losses))
    assert result.checkpoint == tmp_path / "run" / "checkpoints" / "step_0000010"
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["step_0000005", "step_0000010"]
    assert list((tmp_path / "run" / "tb").glob("events.out.tfevents.*"))
    # model.safetensors is the weight average; the raw weights needed to resume sit beside it.
    assert (result.checkpoint / "train_weights.safetensors").is_file()
    raw, avg = load_file(str(result.checkpoint / "train_weights.safetensors")), load_file(str(result.checkpoint / "model.safetensors"))
    assert raw.keys() == avg.keys() and any(not torch.equal(raw[k], avg[k]) for k in raw)
    for key in ("ade_3s", "ade_5s", "ade_8s", "fde_8s", "parse_failure_rate", "cv_ade_8s"):
        assert np.isfinite(result.eval[key]), key
    assert 0.0 <= result.eval["parse_failure_rate"] <= 1.0 and result.eval["num_scenes"] == 4

    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(cfg.sft.seed)
    init = build_policy(cfg, tok, device="cpu")  # the run's starting point (same seed)
    loaded = load_checkpoint(result.checkpoint, device="cpu")
    trained, state = loaded.policy, loaded.state
    assert state["step"] == 10 and state["data_position"]["samples_seen"] == 10 * cfg.sft.batch_size
    changed = [n for (n, a), (_, b) in zip(init.named_parameters(), trained.named_parameters()) if not torch.equal(a, b)]
    assert len(changed) > 0.9 * len(list(init.parameters()))
    before, after = fixed_batch_loss(init, cfg, tok, scenes[0]), fixed_batch_loss(trained, cfg, tok, scenes[0])
    assert after < before - 0.5, (before, after)


def test_resume_after_kill_continues_step_schedule_and_data(scenes, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(sft_cli(scenes, run, "--set", "sft.steps=400", "--set", "sft.ckpt_every=2",
                                    "--set", "sft.eval_every=0"),
                            env=ENV, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 90
        while latest_checkpoint(run) is None and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    killed_at = read_state(latest_checkpoint(run))["step"]
    assert 2 <= killed_at < 400 and killed_at % 2 == 0
    stop = killed_at + 3
    subprocess.run(sft_cli(scenes, run, "--set", "sft.steps=400", "--set", "sft.ckpt_every=2", "--set",
                           "sft.eval_every=0", "--resume", "--max-steps", str(stop)),
                   env=ENV, cwd=tmp_path, check=True, capture_output=True, timeout=120)
    final = latest_checkpoint(run)
    state = read_state(final)
    cfg = load_config(TINY, ["sft.steps=400", "sft.ckpt_every=2", "sft.eval_every=0"])
    assert final.name == f"step_{stop:07d}" and state["step"] == stop
    assert state["data_position"]["samples_seen"] == stop * cfg.sft.batch_size
    # An uninterrupted run to the same step lands on the same weights: same schedule, same data.
    ref = train_sft(cfg, scenes[0], tmp_path / "ref", eval_glob=scenes[1], max_steps=stop, progress=False)
    a, b = load_file(str(final / "model.safetensors")), load_file(str(ref.checkpoint / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    assert read_state(ref.checkpoint)["lr"] == pytest.approx(state["lr"])


def test_resume_without_checkpoint_and_no_arg_learner(tmp_path, monkeypatch, capsys, scenes):
    r = subprocess.run(sft_cli(scenes, tmp_path / "empty", "--resume"), env=ENV, cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "no checkpoint under" in r.stderr
    monkeypatch.chdir(tmp_path)  # no runs/sft here
    assert run_command(learner_main, []) == 2
    err = capsys.readouterr().err
    assert "python -m learner --stage sft" in err and "python -m sim.make_scenes" in err
    assert learner_main(["--help-config"]) == 0
    assert "sft.lr_peak" in capsys.readouterr().out
    assert run_command(learner_main, ["--stage", "sft", "--set", "sft.nope=1"]) == 2
    assert "sft.nope" in capsys.readouterr().err


def test_summary_json_written(scenes, tmp_path):
    r = subprocess.run(sft_cli(scenes, tmp_path / "run", "--set", "sft.steps=2", "--set", "sft.eval_every=0"),
                       env=ENV, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["step"] == 2 and "ade_8s" in summary["eval"]
    assert json.loads((tmp_path / "run" / "sft_summary.json").read_text()) == summary


def test_one_seed_gives_one_checkpoint_whatever_the_environment_threads(scenes, tmp_path):
    """sft.threads fixes the trainer's thread count whatever the process had (an OMP_NUM_THREADS of 1 or 2);
    another sft.threads gives other weights (the float sums' order), which is why it is fixed."""
    def weights(name, before, threads):
        torch.set_num_threads(before)
        cfg = load_config(TINY, ["sft.steps=4", "sft.eval_every=0", f"sft.threads={threads}"])
        done = train_sft(cfg, scenes[0], tmp_path / name, eval_glob=scenes[1], progress=False)
        return load_file(str(done.checkpoint / "model.safetensors"))

    a, b, c = weights("a", 1, 2), weights("b", 2, 2), weights("c", 2, 1)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
