"""The Hugging Face backend on a tiny random PaliGemma: sample, log-probs, value head, checkpoints."""
import dataclasses

import pytest
import torch

transformers = pytest.importorskip("transformers")

from magnified.policy.loading import load_checkpoint  # noqa: E402
from magnified.io.checkpoint import save_checkpoint
from magnified.config import load_config  # noqa: E402
from magnified.policy.hf import HFPolicy  # noqa: E402
from magnified.inputs.tokenizer import build_tokenizer  # noqa: E402

torch.set_num_threads(1)


def tiny_paligemma(vocab_size: int):
    """A randomly initialised PaliGemma: 1-layer SigLIP (32 px, 8 px patches -> 16 image tokens) and a
    2-layer Gemma; the image placeholder id lies just past the text vocabulary, as PaliGemma allows."""
    conf = transformers.PaliGemmaConfig(
        vision_config=dict(model_type="siglip_vision_model", hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=2, image_size=32, patch_size=8, vision_use_head=False),
        text_config=dict(model_type="gemma", hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, num_key_value_heads=1, head_dim=16, vocab_size=vocab_size),
        image_token_index=vocab_size, projection_dim=32, hidden_size=32, vocab_size=vocab_size)
    return transformers.PaliGemmaForConditionalGeneration(conf)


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
