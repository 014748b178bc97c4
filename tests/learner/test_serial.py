"""Serial RLFT (`python -m learner --serial`): the actor inside the learner process, a real subprocess run."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from magnified.io.archive import iter_archive
from magnified.io.checkpoint import latest_checkpoint, read_state

ROOT = Path(__file__).resolve().parents[2]
TINY = str(ROOT / "configs" / "tiny.toml")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, *args], env=ENV, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def serial(root, init, out, steps: int, *extra: str) -> subprocess.CompletedProcess:
    return run("-m", "learner", "--serial", "--config", TINY, "--init", str(init), "--out", str(out),
               "--scenes", str(root / "train" / "*"), "--max-steps", str(steps), *extra)


def test_serial_rlft_trains_on_policy_is_deterministic_and_resumes(tiny_run, tmp_path):
    """Every batch on-policy; a run stopped after 2 steps and resumed to 4 samples exactly what an uninterrupted
    4-step run of the same command did."""
    root, init = tiny_run
    serial(root, init, tmp_path / "a", 4)
    serial(root, init, tmp_path / "b", 2)
    serial(root, init, tmp_path / "b", 4, "--resume")
    state = read_state(latest_checkpoint(tmp_path / "a"))
    assert state["step"] == 4 and state["policy_version"] == 4
    assert read_state(latest_checkpoint(tmp_path / "b"))["step"] == 4
    rollouts = list(iter_archive(tmp_path / "a" / "rollouts"))
    assert len(rollouts) == 4 * 4  # 4 steps of the tiny batch (4)
    assert {r.actor_id for r in rollouts} == {"serial"}
    assert [r.policy_version for r in rollouts] == [v for v in range(4) for _ in range(4)], "every batch on-policy"
    again = list(iter_archive(tmp_path / "b" / "rollouts"))
    assert [r.output_ids.tolist() for r in again] == [r.output_ids.tolist() for r in rollouts], \
        "a resumed serial run samples exactly what the uninterrupted one did"
    before = load_file(str(Path(init) / "model.safetensors"))
    after = load_file(str(latest_checkpoint(tmp_path / "a") / "model.safetensors"))
    assert any(not np.array_equal(before[k], after[k]) for k in before if k in after), "the policy changed"


def test_serial_rlft_with_a_frozen_encoder_and_a_value_warm_up(tiny_run, tmp_path):
    """rl.freeze = encoder keeps the ViT, the prompt encoder and the token table as SFT left them; the
    value warm-up step comes on top of rl.steps and moves only the value head."""
    root, init = tiny_run
    run("-m", "learner", "--serial", "--config", TINY, "--init", str(init), "--out", str(tmp_path / "frozen"),
        "--scenes", str(root / "train" / "*"), "--set", "rl.freeze=encoder", "--set", "rl.value_warmup_steps=1",
        "--set", "rl.steps=2")
    state = read_state(latest_checkpoint(tmp_path / "frozen"))
    assert state["step"] == 3, "1 warm-up step + rl.steps"
    before = load_file(str(Path(init) / "model.safetensors"))
    after = load_file(str(latest_checkpoint(tmp_path / "frozen") / "model.safetensors"))
    frozen = ("patch_embed", "image_pos", "vit", "vit_ln", "tok_emb", "prompt_pos", "encoder", "enc_ln")
    for name in before:
        same = np.array_equal(before[name], after[name])
        assert same == name.startswith(frozen) or name.startswith("value_head"), name


def test_serial_rlft_on_branched_closed_loop_drives_with_informative_scenes(tiny_run, tmp_path):
    """actor.branching: every archived rollout is a plan of a group of 2 forked at one re-plan point of a drive;
    rl.scene_selection = informative runs alongside (the screening needs groups)."""
    root, init = tiny_run
    serial(root, init, tmp_path / "b", 2, "--set", "actor.mode=closed_loop", "--set", "actor.branching=true",
           "--set", "actor.replan_every=40", "--set", "actor.samples_per_scene=2", "--set", "rl.baseline=group",
           "--set", "rl.scene_selection=informative")  # 2 re-plans x 2 branches: one scene fills a batch of 4
    rollouts = list(iter_archive(tmp_path / "b" / "rollouts"))
    assert len(rollouts) == 2 * 4 and all(r.mode == "closed_loop" for r in rollouts)
    groups = {}
    for r in rollouts:
        groups.setdefault(r.group_id, []).append(r)
    assert all(len(g) == 2 and len({(r.episode_id, r.replan_index) for r in g}) == 1 for g in groups.values())
    assert read_state(latest_checkpoint(tmp_path / "b"))["step"] == 2


def test_serial_rlft_with_median_plans_archives_them_beside_the_samples(tiny_run, tmp_path):
    root, init = tiny_run
    serial(root, init, tmp_path / "m", 2, "--set", "rl.counterfactual=3", "--set", "actor.median_plans=true",
           "--set", "rl.batch_size=6", "--set", "actor.samples_per_scene=2")
    rollouts = list(iter_archive(tmp_path / "m" / "rollouts"))
    assert [r.decoding for r in rollouts] == ["", "", "median"] * 4  # 2 steps of 2 scenes: K = 2 samples + 1
    median = [r for r in rollouts if r.decoding == "median"]
    assert all(len(r.alt_positions) > 0 for r in median) and len({r.group_id for r in median}) == 4
    proc = run("-m", "magnified.rl.trend", str(tmp_path / "m"), "--median", "--bins", "2")
    assert "4 groups of plans" in proc.stdout


def test_serial_rlft_saves_the_weight_average_and_resumes_from_the_raw_weights(tiny_run, tmp_path):
    """rl.ema_decay: model.safetensors is the average, train_weights.safetensors the raw weights, and a resumed
    run trains on from the raw ones, ending where the uninterrupted run ends."""
    root, init = tiny_run
    ema = ("--set", "rl.ema_decay=0.9")
    serial(root, init, tmp_path / "full", 4, *ema)
    serial(root, init, tmp_path / "split", 2, *ema)
    serial(root, init, tmp_path / "split", 4, "--resume", *ema)
    files = {}
    for name in ("full", "split"):
        ck = latest_checkpoint(tmp_path / name)
        files[name] = (load_file(str(ck / "model.safetensors")), load_file(str(ck / "train_weights.safetensors")))
    average, raw = files["full"]
    assert any(not np.allclose(average[k], raw[k]) for k in raw if raw[k].dtype.kind == "f"), "the average is not raw"
    for mine, theirs in zip(files["split"], files["full"]):
        for k in theirs:
            np.testing.assert_allclose(mine[k], theirs[k], rtol=1e-5, atol=1e-6, err_msg=k)
    full = [r.output_ids.tolist() for r in iter_archive(tmp_path / "full" / "rollouts")]
    split = [r.output_ids.tolist() for r in iter_archive(tmp_path / "split" / "rollouts")]
    assert split == full, "the actors sampled the raw weights after the resume too"


def test_serial_rlft_samples_the_weight_average_with_sample_average(tiny_run, tmp_path):
    """rl.sample_average: the rollouts of policy version v are sampled from the average the step-v checkpoint
    saves (model.safetensors), not from its raw weights: the recorded log-probs are the average's."""
    import torch

    from magnified.io.checkpoint import load_train_weights
    from magnified.policy.loading import load_checkpoint
    from magnified.rl.batch import rollouts_to_batch
    from magnified.rl.loss import token_logprobs

    root, init = tiny_run
    serial(root, init, tmp_path / "avg", 2, "--set", "rl.ema_decay=0.5", "--set", "rl.sample_average=true",
           "--set", "rl.ckpt_every=1", "--set", "rl.lr_peak=3e-3")
    ck = tmp_path / "avg" / "checkpoints" / "step_0000001"
    rollouts = [r for r in iter_archive(tmp_path / "avg" / "rollouts") if r.policy_version == 1]
    assert rollouts, "the second step's rollouts were sampled by version 1"
    loaded = load_checkpoint(ck)
    batch = rollouts_to_batch(rollouts, loaded.tokenizer.pad_id)
    gaps = {}
    for name in ("average", "raw"):
        policy = loaded.policy
        if name == "raw":
            assert load_train_weights(ck, policy)
        policy.eval()
        with torch.no_grad():
            logits = policy(batch.images, batch.prompt_ids, batch.prompt_mask, batch.actions).logits
        lp, _ = token_logprobs(logits, batch.actions, loaded.cfg.rl.temperature)
        gaps[name] = (lp - batch.behaviour_logprobs).abs()[batch.mask].max().item()
    assert gaps["average"] < 1e-3 < gaps["raw"], gaps
