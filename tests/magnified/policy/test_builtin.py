"""The built-in policy: shapes and masks, sampled vs teacher-forced log-probs, KV cache vs recompute."""
import dataclasses

import pytest
import torch

from magnified.config import ConfigError, load_config
from magnified.policy.builtin import BuiltinPolicy
from magnified.policy.base import SampleOutput, finish_sample, sft_loss
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup():
    cfg = load_config("configs/tiny.toml")
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu")
    return cfg, tok, policy


def batch(cfg, tok, B=3, P=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    px = cfg.raster.raster_px
    images = torch.randint(0, 256, (B, px, px, 3), dtype=torch.uint8, generator=g)
    prompt_ids = torch.randint(4, tok.vocab_size, (B, P), generator=g)
    prompt_mask = torch.ones(B, P, dtype=torch.bool)
    prompt_mask[1, P // 2:] = False  # a padded row
    prompt_ids[~prompt_mask] = tok.pad_id
    return images, prompt_ids, prompt_mask


def eos_biased(policy, tok, strength):
    """A copy whose logits favour EOS by `strength` (through dec_ln's bias) so rows stop early."""
    p = BuiltinPolicy(policy.shape)
    p.load_state_dict(policy.state_dict())
    with torch.no_grad():
        p.dec_ln.bias.fill_(1.0)
        p.lm_head.weight[tok.eos_id] = strength / policy.shape.d_model
    return p


def test_forward_shapes(setup):
    cfg, tok, policy = setup
    images, prompt_ids, prompt_mask = batch(cfg, tok)
    target = torch.randint(4, tok.vocab_size, (3, 9))
    out = policy(images, prompt_ids, prompt_mask, target)
    assert out.logits.shape == (3, 9, tok.vocab_size)
    assert out.values.shape == (3, 9)
    assert out.hidden.shape == (3, 9, cfg.model.d_model)
    assert policy.vocab_size == tok.vocab_size and policy.device.type == "cpu"


def test_causal_and_padding_invariant(setup):
    cfg, tok, policy = setup
    images, prompt_ids, prompt_mask = batch(cfg, tok)
    target = torch.randint(4, tok.vocab_size, (3, 9))
    ref = policy(images, prompt_ids, prompt_mask, target)
    # Changing a later target token leaves earlier positions alone (causal decoder).
    t2 = target.clone()
    t2[:, 6] = (t2[:, 6] + 1) % tok.vocab_size
    out = policy(images, prompt_ids, prompt_mask, t2)
    torch.testing.assert_close(out.logits[:, :7], ref.logits[:, :7])
    assert not torch.allclose(out.logits[:, 7], ref.logits[:, 7])
    # Extra prompt padding (any pad id) changes nothing.
    ids = torch.cat([prompt_ids, torch.full((3, 5), 7)], 1)
    mask = torch.cat([prompt_mask, torch.zeros(3, 5, dtype=torch.bool)], 1)
    out = policy(images, ids, mask, target)
    torch.testing.assert_close(out.logits, ref.logits, atol=1e-5, rtol=1e-5)
    # ...while a change in a real prompt token or the image does change the plan distribution.
    ids = prompt_ids.clone()
    ids[0, 0] = (ids[0, 0] + 1) % tok.vocab_size
    assert not torch.allclose(policy(images, ids, prompt_mask, target).logits[0], ref.logits[0])
    img = images.clone()
    img[0] = 255 - img[0]
    assert not torch.allclose(policy(img, prompt_ids, prompt_mask, target).logits[0], ref.logits[0])


def test_sample_masks_and_early_stop(setup):
    cfg, tok, policy = setup
    images, prompt_ids, prompt_mask = batch(cfg, tok, B=6)
    p = eos_biased(policy, tok, strength=4.0)
    out = p.sample(images, prompt_ids, prompt_mask, max_new_tokens=30, generator=torch.Generator().manual_seed(3))
    assert isinstance(out, SampleOutput)
    B, L = out.tokens.shape
    assert B == 6 and 1 <= L <= 30
    assert out.tokens.dtype == torch.int64 and out.logprobs.dtype == torch.float32 and out.mask.dtype == torch.bool
    lengths = out.mask.sum(1)
    assert len(set(lengths.tolist())) > 1, "rows should stop at different times"
    for b in range(B):
        n = int(lengths[b])
        assert out.mask[b, :n].all() and not out.mask[b, n:].any()
        has_eos = bool((out.tokens[b, :n] == tok.eos_id).any())
        if n < L:
            assert has_eos  # a row only stops early by writing EOS
        if has_eos:  # the first EOS is the last masked token
            assert out.tokens[b, n - 1] == tok.eos_id and not (out.tokens[b, :n - 1] == tok.eos_id).any()
        assert (out.tokens[b, n:] == tok.pad_id).all() and (out.logprobs[b, n:] == 0).all()
        assert (out.logprobs[b, :n] <= 0).all()
    # Stops as soon as all rows are done: with EOS dominant everyone stops at step 1.
    out = eos_biased(policy, tok, strength=200.0).sample(images, prompt_ids, prompt_mask, 30, greedy=True)
    assert out.tokens.shape == (6, 1) and (out.tokens == tok.eos_id).all() and out.mask.all()
    # Max length reached without EOS: every row is full length.
    out = policy.sample(images, prompt_ids, prompt_mask, 5, greedy=True)
    assert out.tokens.shape == (6, 5)


def test_finish_sample_masks_after_first_eos():
    eos, pad = 2, 0
    toks = [torch.tensor([5, 2]), torch.tensor([2, 7]), torch.tensor([2, 2])]
    lps = [torch.tensor([-1.0, -2.0]), torch.tensor([-3.0, -4.0]), torch.tensor([-5.0, -6.0])]
    out = finish_sample(toks, lps, eos, pad)
    assert out.tokens.tolist() == [[5, 2, 0], [2, 0, 0]]
    assert out.mask.tolist() == [[True, True, False], [True, False, False]]
    assert out.logprobs.tolist() == [[-1.0, -3.0, 0.0], [-2.0, 0.0, 0.0]]


@pytest.mark.parametrize("temperature", [1.0, 0.7])
def test_sampled_logprobs_equal_teacher_forced(setup, temperature):
    cfg, tok, policy = setup
    p = eos_biased(policy, tok, strength=3.0).double()
    images, prompt_ids, prompt_mask = batch(cfg, tok, B=5)
    out = p.sample(images, prompt_ids, prompt_mask, max_new_tokens=40, temperature=temperature,
                   generator=torch.Generator().manual_seed(1))
    assert out.mask.sum() > 10
    with torch.no_grad():
        logits = p(images, prompt_ids, prompt_mask, out.tokens).logits / temperature  # (B, L, V)
    tf = torch.log_softmax(logits, -1).gather(-1, out.tokens.unsqueeze(-1)).squeeze(-1)
    diff = (tf.float() - out.logprobs).abs()[out.mask]
    assert diff.max().item() < 1e-5


def test_sampled_logprobs_float32(setup):
    cfg, tok, policy = setup
    images, prompt_ids, prompt_mask = batch(cfg, tok, B=4)
    out = policy.sample(images, prompt_ids, prompt_mask, max_new_tokens=40, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        tf = policy(images, prompt_ids, prompt_mask, out.tokens).logprobs_of(out.tokens)
    assert (tf - out.logprobs).abs()[out.mask].max().item() < 1e-5


def test_kv_cache_matches_full_recompute(setup):
    cfg, tok, policy = setup
    images, prompt_ids, prompt_mask = batch(cfg, tok, B=4)
    cached = policy.sample(images, prompt_ids, prompt_mask, 40, greedy=True)
    full = policy.sample(images, prompt_ids, prompt_mask, 40, greedy=True, use_cache=False)
    assert torch.equal(cached.tokens, full.tokens) and torch.equal(cached.mask, full.mask)
    torch.testing.assert_close(cached.logprobs, full.logprobs, atol=1e-5, rtol=0)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    a = policy.sample(images, prompt_ids, prompt_mask, 40, generator=g1)
    b = policy.sample(images, prompt_ids, prompt_mask, 40, generator=g2, use_cache=False)
    assert torch.equal(a.tokens, b.tokens)


def test_encoder_runs_once_per_sample(setup):
    cfg, tok, policy = setup
    calls = []
    hook = policy.encoder[0].register_forward_hook(lambda *a: calls.append(1))
    try:
        policy.sample(*batch(cfg, tok), 20, greedy=True)
    finally:
        hook.remove()
    assert len(calls) == 1


@pytest.mark.parametrize("use_cache", [True, False])
def test_k_plans_from_one_encoding_equal_k_copies_of_the_input(setup, use_cache):
    """samples = K decodes row b * K + j from input b's one encoding, drawing as K copies of the input would."""
    cfg, tok, policy = setup
    inputs, K = batch(cfg, tok), 4
    calls = []
    hook = policy.encoder[0].register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    try:
        shared = policy.sample(*inputs, 40, generator=torch.Generator().manual_seed(3), samples=K, use_cache=use_cache)
    finally:
        hook.remove()
    assert calls == [3], "the encoder runs once, on the 3 distinct inputs"
    copies = policy.sample(*(t.repeat_interleave(K, 0) for t in inputs), 40, generator=torch.Generator().manual_seed(3),
                           use_cache=use_cache)
    assert shared.tokens.shape[0] == 3 * K and torch.equal(shared.tokens, copies.tokens)
    torch.testing.assert_close(shared.logprobs, copies.logprobs, atol=1e-5, rtol=0)
    assert len({tuple(r) for r in shared.tokens[:K].tolist()}) > 1, "the K plans of one input differ"
    with pytest.raises(ValueError, match="samples must be >= 1"):
        policy.sample(*inputs, 40, samples=0)


def test_sft_loss_ignores_padding():
    torch.manual_seed(0)
    logits = torch.randn(2, 4, 7)
    target = torch.randint(0, 7, (2, 4))
    mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    ref = sft_loss(logits, target, mask)
    logits2 = logits.clone()
    logits2[~mask] = 100.0
    assert torch.allclose(sft_loss(logits2, target, mask), ref)
    expect = torch.nn.functional.cross_entropy(logits[mask], target[mask])
    assert torch.allclose(ref, expect)


def test_default_size_and_config_errors():
    cfg = load_config()
    tok = build_tokenizer(cfg.tokenizer)
    policy = BuiltinPolicy.from_config(cfg, tok)
    assert 1_000_000 <= policy.num_parameters() <= 5_000_000
    assert policy.shape.num_image_tokens == (128 // 32) ** 2  # 128 px rasters in 32 px patches
    bad = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, n_heads=3))
    with pytest.raises(ValueError, match="n_heads"):
        BuiltinPolicy.from_config(bad, tok)
    images = torch.zeros(1, 64, 64, 3, dtype=torch.uint8)
    with pytest.raises(ValueError, match="128"):
        policy.encode(images, torch.zeros(1, 3, dtype=torch.long), torch.ones(1, 3, dtype=torch.bool))
    with pytest.raises(ConfigError, match="backend"):
        build_policy(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, backend="nope")), tok)


def test_the_learner_scores_samples_at_their_temperature(setup):
    """At T = 0.7 the learner's teacher-forced log-probs (magnified.rl.loss, as RLFTLearner calls it) equal
    the actor's recorded ones, so unchanged weights give importance weights of 1 and a zero KL."""
    from magnified.rl.loss import rl_loss, token_logprobs

    cfg, tok, policy = setup
    p = eos_biased(policy, tok, strength=3.0)
    images, prompt_ids, prompt_mask = batch(cfg, tok, B=5)
    out = p.sample(images, prompt_ids, prompt_mask, max_new_tokens=40, temperature=0.7,
                   generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        logits = p(images, prompt_ids, prompt_mask, out.tokens).logits  # (B, L, V), at T = 1
    lp, _ = token_logprobs(logits, out.tokens, temperature=0.7)
    assert (lp - out.logprobs).abs()[out.mask].max().item() < 1e-4
    zeros = torch.zeros_like(out.logprobs)
    kwargs = dict(alpha=0.5, behaviour_logprobs=out.logprobs, importance_clip=100.0)
    at_t = rl_loss(logits, logits, zeros, out.tokens, zeros, out.mask, temperature=0.7, **kwargs)
    assert float(at_t.importance_weight_mean) == pytest.approx(1.0, abs=1e-4)
    assert float(at_t.kl_per_token) == pytest.approx(0.0, abs=1e-6)
    at_one, _ = token_logprobs(logits, out.tokens)  # what a learner ignoring rl.temperature computes
    assert (at_one - out.logprobs).abs()[out.mask].max().item() > 0.05, "T matters: the check can fail"


@pytest.mark.parametrize("freeze", ["none", "vision", "encoder"])
def test_shared_pass_gives_the_plain_forward(setup, freeze):
    """rl.freeze's shared pass (each distinct input encoded once, the grammar's mask computed once, the frozen
    part's output reused) changes neither the logits, the values nor the gradients of the parts that train."""
    cfg, tok, policy = setup
    images, prompt_ids, prompt_mask = batch(cfg, tok)
    rows = torch.tensor([0, 1, 1, 2, 0])  # plans of one scene share their inputs
    images, prompt_ids, prompt_mask = images[rows], prompt_ids[rows], prompt_mask[rows]
    target = policy.sample(images, prompt_ids, prompt_mask, 12, generator=torch.Generator().manual_seed(1)).tokens
    shared = policy.shared_pass(images, prompt_ids, prompt_mask, target, freeze)
    assert shared.rows.tolist() == [0, 1, 1, 2, 0] and shared.first.tolist() == [0, 1, 3]
    assert shared.allowed.shape == (5, target.shape[1], tok.vocab_size)
    outs = []
    for kw in ({}, {"shared": shared}):
        policy.zero_grad(set_to_none=True)
        out = policy(images, prompt_ids, prompt_mask, target, **kw)
        (out.logits.logsumexp(-1).sum() + out.values.sum()).backward()
        outs.append((out, {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}))
    (plain, plain_grads), (reused, reused_grads) = outs
    torch.testing.assert_close(reused.logits, plain.logits, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(reused.values, plain.values, rtol=1e-5, atol=1e-5)
    frozen = {id(p) for p in ([] if freeze == "none" else policy.frozen_parameters(freeze))}
    trained = {n for n, p in policy.named_parameters() if id(p) not in frozen}
    # the frozen part gets no gradient from the shared pass (the token table still does, as the decoder's input)
    assert set(reused_grads) - {"tok_emb.weight"} == trained - {"tok_emb.weight"}
    for name in trained:
        torch.testing.assert_close(reused_grads[name], plain_grads[name], rtol=1e-4, atol=1e-6)


def test_frozen_parts():
    cfg = load_config("configs/tiny.toml")
    policy = build_policy(cfg, build_tokenizer(cfg.tokenizer), device="cpu")
    names = {id(p): n for n, p in policy.named_parameters()}
    vision = {names[id(p)].split(".")[0] for p in policy.frozen_parameters("vision")}
    encoder = {names[id(p)].split(".")[0] for p in policy.frozen_parameters("encoder")}
    assert vision == {"patch_embed", "image_pos", "vit", "vit_ln"}
    assert encoder == vision | {"tok_emb", "prompt_pos", "encoder", "enc_ln"}  # the decoder and the heads train
    with pytest.raises(ValueError, match="rl.freeze"):
        policy.frozen_parameters("decoder")
    policy.init_value_head()  # the model's own init: zero biases, small weights, so V starts near 0
    assert all(float(m.bias.detach().abs().max()) == 0 for m in policy.value_head if isinstance(m, torch.nn.Linear))
    assert float(policy.value_head[0].weight.detach().std()) == pytest.approx(0.02, rel=0.2)
