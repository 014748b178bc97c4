"""Checkpoints: save -> load gives identical outputs, optimizer/RNG round trips, atomic writes."""
import errno
import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from magnified.io.checkpoint import (CheckpointError, capture_rng, checkpoint_dir, latest_checkpoint, load_optimizer_state, restore_rng, save_checkpoint)
from magnified.policy.loading import load_checkpoint
from magnified.config import load_config
from magnified.policy.base import sft_loss
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import BuiltinTokenizer, build_tokenizer

torch.set_num_threads(1)


@pytest.fixture()
def trained(tmp_path):
    cfg = load_config("configs/tiny.toml", ["model.d_model=16"])
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu")
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    images = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    prompt = torch.randint(4, tok.vocab_size, (2, 6))
    pmask = torch.ones(2, 6, dtype=torch.bool)
    target = torch.randint(4, tok.vocab_size, (2, 5))
    tmask = torch.ones(2, 5, dtype=torch.bool)
    inputs = (images, prompt, pmask, target, tmask)

    def step(p, o):
        loss = sft_loss(p(*inputs[:4]).logits, target, tmask)
        o.zero_grad()
        loss.backward()
        o.step()

    step(policy, opt)
    return cfg, tok, policy, opt, inputs, step


def test_save_load_identical_outputs(tmp_path, trained):
    cfg, tok, policy, opt, inputs, _ = trained
    d = save_checkpoint(checkpoint_dir(tmp_path, 1), policy, tok, cfg,
                        {"step": 1, "data_position": {"samples_seen": 2}}, optimizer=opt)
    assert d == tmp_path / "checkpoints" / "step_0000001"
    assert sorted(p.name for p in d.iterdir()) == ["config.toml", "manifest.json", "model.safetensors",
                                                     "optimizer.safetensors", "state.json", "tokenizer.json"]
    loaded = load_checkpoint(d, device="cpu")
    p2, tok2, cfg2, state = loaded.policy, loaded.tokenizer, loaded.cfg, loaded.state
    assert cfg2 == cfg and tok2.vocab_size == tok.vocab_size
    assert state["step"] == 1 and state["policy_version"] == 1 and state["data_position"] == {"samples_seen": 2}
    with torch.no_grad():
        a, b = policy(*inputs[:4]), p2(*inputs[:4])
    assert torch.equal(a.logits, b.logits) and torch.equal(a.values, b.values)
    s1 = policy.sample(*inputs[:3], 12, generator=torch.Generator().manual_seed(0))
    s2 = p2.sample(*inputs[:3], 12, generator=torch.Generator().manual_seed(0))
    assert torch.equal(s1.tokens, s2.tokens) and torch.equal(s1.logprobs, s2.logprobs)
    with safe_open(str(d / "model.safetensors"), framework="pt") as f:  # plain safetensors, no pickle
        assert set(f.keys()) == set(policy.state_dict())


def test_optimizer_round_trip(tmp_path, trained):
    cfg, tok, policy, opt, inputs, step = trained
    d = save_checkpoint(tmp_path / "ck", policy, tok, cfg, {"step": 1}, optimizer=opt)
    p2 = load_checkpoint(d, device="cpu").policy
    opt2 = torch.optim.AdamW(p2.parameters(), lr=5.0)  # wrong lr: the checkpoint's must win
    load_optimizer_state(d, opt2)
    assert opt2.param_groups[0]["lr"] == 1e-3 and opt2.param_groups[0]["betas"] == (0.9, 0.999)
    step(policy, opt)
    step(p2, opt2)
    for (n, x), (_, y) in zip(policy.named_parameters(), p2.named_parameters()):
        assert torch.equal(x, y), n
    no_opt = save_checkpoint(tmp_path / "weights_only", policy, tok, cfg, {"step": 2})
    with pytest.raises(CheckpointError, match="weights_only"):
        load_optimizer_state(no_opt, opt2)


def test_rng_state_is_json_and_restores():
    state = json.loads(json.dumps(capture_rng()))
    a = (torch.rand(3), np.random.rand(3), __import__("random").random())
    restore_rng(state)
    b = (torch.rand(3), np.random.rand(3), __import__("random").random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


class FullDiskTokenizer(BuiltinTokenizer):
    """A real tokenizer whose save fails the way a full disk does (fault injection)."""

    def save(self, directory):
        raise OSError(errno.ENOSPC, "No space left on device")


def test_atomic_write_and_latest(tmp_path, trained, capsys):
    cfg, tok, policy, opt, _, _ = trained
    run = tmp_path / "run"
    assert latest_checkpoint(run) is None
    save_checkpoint(checkpoint_dir(run, 3), policy, tok, cfg, {"step": 3})
    save_checkpoint(checkpoint_dir(run, 12), policy, tok, cfg, {"step": 12})
    with pytest.raises(CheckpointError, match="step_0000020"):
        save_checkpoint(checkpoint_dir(run, 20), policy, FullDiskTokenizer(), cfg, {"step": 20})
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["step_0000003", "step_0000012"]  # nothing half-written is left behind
    (run / "checkpoints" / "step_0000099.tmp-abc").mkdir()  # a crashed writer's temp dir
    (run / "checkpoints" / "step_0000050").mkdir()  # unfinished (no manifest)
    assert latest_checkpoint(run) == checkpoint_dir(run, 12)
    assert "skipping" in capsys.readouterr().err
    # Re-saving a step replaces it whole.
    save_checkpoint(checkpoint_dir(run, 12), policy, tok, cfg, {"step": 12, "policy_version": 7})
    assert json.loads((checkpoint_dir(run, 12) / "state.json").read_text())["policy_version"] == 7


def test_load_errors_name_the_path(tmp_path, trained):
    cfg, tok, policy, _, _, _ = trained
    with pytest.raises(CheckpointError, match="nowhere"):
        load_checkpoint(tmp_path / "nowhere")
    d = save_checkpoint(tmp_path / "ck", policy, tok, cfg, {"step": 1})
    (d / "model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(CheckpointError, match="model.safetensors"):
        load_checkpoint(d, device="cpu")
    (d / "config.toml").unlink()
    with pytest.raises(CheckpointError, match="config.toml"):
        load_checkpoint(d, device="cpu")


def test_a_flipped_byte_in_any_file_is_refused_naming_the_file(tmp_path, trained):
    cfg, tok, policy, opt, _, _ = trained
    d = save_checkpoint(tmp_path / "ck", policy, tok, cfg, {"step": 1}, optimizer=opt)
    manifest = json.loads((d / "manifest.json").read_text())["sha256"]
    assert sorted(manifest) == ["config.toml", "model.safetensors", "optimizer.safetensors", "state.json",
                                "tokenizer.json"]
    for name in manifest:
        clean = (d / name).read_bytes()
        damaged = bytearray(clean)
        damaged[len(damaged) // 2] ^= 0x01  # inside the tensor data for the safetensors files
        (d / name).write_bytes(bytes(damaged))
        with pytest.raises(CheckpointError, match=f"{name}: sha256 differs"):
            load_checkpoint(d, device="cpu")
        (d / name).write_bytes(clean)
    load_checkpoint(d, device="cpu")
    (d / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="unfinished"):
        load_checkpoint(d, device="cpu")
