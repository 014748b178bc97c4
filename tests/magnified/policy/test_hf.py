"""The Hugging Face backend on a tiny random PaliGemma: sample, log-probs, value head, checkpoints."""
import dataclasses

import pytest
import torch

transformers = pytest.importorskip("transformers")

from magnified.policy.loading import load_checkpoint  # noqa: E402
from magnified.io.checkpoint import save_checkpoint
from magnified.config import load_config  # noqa: E402
from magnified.policy.hf import HFPolicy, tiny_paligemma  # noqa: E402
from magnified.inputs.tokenizer import build_tokenizer  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup():
    cfg = load_config("configs/tiny.toml", ["model.backend=hf"])
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = HFPolicy.wrap(tiny_paligemma(tok.vocab_size), tok)
    g = torch.Generator().manual_seed(0)
    B, P = 3, 7
    images = torch.randint(0, 256, (B, 64, 64, 3), dtype=torch.uint8, generator=g)
    prompt_ids = torch.randint(4, tok.vocab_size, (B, P), generator=g)
    prompt_mask = torch.ones(B, P, dtype=torch.bool)
    prompt_mask[1, 4:] = False
    prompt_mask[2, 2:] = False
    prompt_ids[~prompt_mask] = tok.pad_id
    return cfg, tok, policy, (images, prompt_ids, prompt_mask)


def test_sample_and_forward_shapes(setup):
    cfg, tok, policy, inputs = setup
    out = policy.sample(*inputs, max_new_tokens=12, generator=torch.Generator().manual_seed(0))
    assert out.tokens.shape == out.logprobs.shape == out.mask.shape and out.tokens.shape[0] == 3
    assert out.tokens.shape[1] <= 12 and out.mask[:, 0].all()
    assert int(out.tokens.max()) < tok.vocab_size  # never the image placeholder
    fwd = policy(*inputs, out.tokens)
    B, L = out.tokens.shape
    assert fwd.logits.shape == (B, L, tok.vocab_size) and fwd.values.shape == (B, L) and fwd.hidden.shape == (B, L, 32)
    assert torch.isfinite(fwd.values).all()
    fwd.values.sum().backward()  # the value head trains, through the backbone's last hidden states
    assert policy.value_head[0].weight.grad is not None and policy.value_head[0].weight.grad.abs().sum() > 0
    policy.zero_grad()


def test_logprobs_match_teacher_forced_and_cache(setup):
    cfg, tok, policy, inputs = setup
    p = HFPolicy.wrap(tiny_paligemma(tok.vocab_size), tok)
    p.load_state_dict(policy.state_dict())
    p = p.double()
    out = p.sample(*inputs, max_new_tokens=15, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        tf = p(*inputs, out.tokens).logprobs_of(out.tokens)
    assert (tf.float() - out.logprobs).abs()[out.mask].max().item() < 1e-5
    a = p.sample(*inputs, max_new_tokens=15, greedy=True)
    b = p.sample(*inputs, max_new_tokens=15, greedy=True, use_cache=False)
    assert torch.equal(a.tokens, b.tokens)


@pytest.mark.parametrize("use_cache", [True, False])
def test_k_plans_from_one_prefill_equal_k_copies_of_the_input(setup, use_cache):
    """samples = K prefills each prefix once and expands its KV cache: the draws match K copies of the input."""
    cfg, tok, policy, inputs = setup
    K = 3
    shared = policy.sample(*inputs, max_new_tokens=12, generator=torch.Generator().manual_seed(2), samples=K,
                           use_cache=use_cache)
    copies = policy.sample(*(t.repeat_interleave(K, 0) for t in inputs), max_new_tokens=12,
                           generator=torch.Generator().manual_seed(2), use_cache=use_cache)
    assert shared.tokens.shape[0] == 3 * K and torch.equal(shared.tokens, copies.tokens)
    torch.testing.assert_close(shared.logprobs, copies.logprobs, atol=1e-4, rtol=0)


def test_prompt_padding_does_not_leak(setup):
    cfg, tok, policy, (images, prompt_ids, prompt_mask) = setup
    target = torch.randint(4, tok.vocab_size, (3, 6))
    with torch.no_grad():
        full = policy(images, prompt_ids, prompt_mask, target)
        alone = policy(images[2:], prompt_ids[2:, :2], prompt_mask[2:, :2], target[2:])
    torch.testing.assert_close(alone.logits, full.logits[2:], atol=1e-5, rtol=1e-5)


def test_checkpoint_round_trip(setup, tmp_path):
    cfg, tok, policy, inputs = setup
    d = save_checkpoint(tmp_path / "ck", policy, tok, cfg, {"step": 4})
    assert (d / "hf_config.json").is_file() and (d / "hf_policy.json").is_file()
    loaded = load_checkpoint(d, device="cpu")
    p2, cfg2, state = loaded.policy, loaded.cfg, loaded.state
    assert isinstance(p2, HFPolicy) and cfg2.model.backend == "hf" and state["step"] == 4
    target = torch.randint(4, tok.vocab_size, (3, 5))
    with torch.no_grad():
        a, b = policy(*inputs, target), p2(*inputs, target)
    assert torch.equal(a.logits, b.logits) and torch.equal(a.values, b.values)
    # The tied LM head stays tied after loading.
    emb = p2.model.get_input_embeddings().weight
    assert p2.model.lm_head.weight.data_ptr() == emb.data_ptr()


def test_needs_a_model_path(setup):
    cfg, tok, _, _ = setup
    from magnified.policy.registry import build_policy
    with pytest.raises(ValueError, match="hf_model_path"):
        build_policy(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, hf_model_path="")), tok)


@pytest.mark.slow  # about 30 s: four real commands on the tiny model
def test_make_tiny_then_sft_rlft_and_eval_with_the_hf_backend(tmp_path, capsys):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    from magnified.io.checkpoint import latest_checkpoint, read_state
    from magnified.policy.hf import main as hf_main

    root = Path(__file__).resolve().parents[3]
    tiny, hf = str(root / "configs" / "tiny.toml"), ["--set", "model.backend=hf"]
    assert hf_main(["make-tiny", str(tmp_path / "tiny"), "--config", tiny]) == 0
    assert "model.hf_model_path=" in capsys.readouterr().out
    assert {"config.json", "model.safetensors", "tokenizer.json"} <= {p.name for p in (tmp_path / "tiny").iterdir()}
    assert hf_main(["make-tiny", str(tmp_path / "tiny" / "config.json")]) == 2  # a file, not a directory
    assert capsys.readouterr().err.startswith("error: ")

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(root)}

    def run(*args: str) -> str:
        proc = subprocess.run([sys.executable, "-m", *args], env=env, cwd=root, capture_output=True, text=True,
                              timeout=300, check=False)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return proc.stdout

    scenes = str(tmp_path / "scenes" / "*")
    run("sim.make_scenes", "--config", tiny, "--out", str(tmp_path / "scenes"), "--num-scenes", "6", "--seed", "1")
    run("learner", "--stage", "sft", "--config", tiny, *hf, "--set", f"model.hf_model_path={tmp_path / 'tiny'}",
        "--scenes", scenes, "--eval-scenes", scenes, "--out", str(tmp_path / "sft"), "--max-steps", "2")
    sft = latest_checkpoint(tmp_path / "sft")
    assert (sft / "hf_config.json").is_file() and read_state(sft)["step"] == 2
    run("learner", "--serial", "--config", tiny, "--init", str(sft), "--scenes", scenes, "--out",
        str(tmp_path / "rlft"), "--max-steps", "1")
    rlft = latest_checkpoint(tmp_path / "rlft")
    assert read_state(rlft)["step"] == 1 and load_checkpoint(rlft, device="cpu").cfg.model.backend == "hf"
    run("sim.closed_loop_eval", "--policy", str(rlft), "--config", tiny, "--scenes", scenes, "--num-scenes", "2",
        "--out", str(tmp_path / "eval"))
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["num_scenes"] == 2 and metrics["config"]["policy"] == str(rlft)
