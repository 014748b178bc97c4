"""Decoding speed: KV-cached sampling vs full recompute (same model, same run), and vs transformers' generate."""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from magnified.config import load_config
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer
from magnified.inputs.codec import encode_plan


def default_output_tokens(cfg, tok) -> int:
    """Tokens of a typical plan at the config's waypoint count (a 10 m/s gentle curve), EOS included."""
    t = (np.arange(cfg.trajectory.num_waypoints) + 1) / cfg.trajectory.output_hz  # (N,) [s]
    xy = np.stack([10.0 * t, 0.15 * t ** 2], axis=-1)  # (N, 2) [m]
    return len(tok.encode(encode_plan(xy)).ids) + 1


def timed(fn, repeats: int) -> float:
    """Best wall time [s] of `repeats` calls after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def hf_generate_tokens_per_s(vocab: int, prefix: int, new_tokens: int, batch: int, d_model: int,
                             layers: int, heads: int, repeats: int) -> tuple[float, int]:
    """transformers' generate (greedy, KV cache) on a random GPT-2 of matching width/depth and context."""
    import transformers
    conf = transformers.GPT2Config(vocab_size=vocab, n_positions=prefix + new_tokens + 8, n_embd=d_model,
                                   n_layer=layers, n_head=heads, eos_token_id=None, bos_token_id=None)
    torch.manual_seed(0)
    model = transformers.GPT2LMHeadModel(conf).eval()
    ids = torch.randint(4, vocab, (batch, prefix))
    attn = torch.ones_like(ids)
    kwargs = dict(max_new_tokens=new_tokens, min_new_tokens=new_tokens, do_sample=False, use_cache=True,
                  pad_token_id=0, attention_mask=attn)
    with torch.no_grad():
        dt = timed(lambda: model.generate(ids, **kwargs), repeats)
    return batch * new_tokens / dt, sum(p.numel() for p in model.parameters())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default=None)
    p.add_argument("--batch", type=int, default=16, help="rows per sample call (actor.scenes_per_batch x samples_per_scene)")
    p.add_argument("--prompt-tokens", type=int, default=150, help="prompt length (the compact prompt is ~130-170)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-hf", action="store_true", help="skip the transformers generate comparison")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config)
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu").eval()
    # A random model rarely writes EOS; bias it off so every run decodes exactly n_out tokens.
    with torch.no_grad():
        policy.lm_head.weight[tok.eos_id] = -1.0
    n_out = min(default_output_tokens(cfg, tok), cfg.model.max_output_tokens)
    px = cfg.raster.raster_px
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (args.batch, px, px, 3), dtype=torch.uint8, generator=g)
    prompt = torch.randint(4, tok.vocab_size, (args.batch, args.prompt_tokens), generator=g)
    mask = torch.ones_like(prompt, dtype=torch.bool)

    def run(use_cache: bool):
        out = policy.sample(images, prompt, mask, n_out, greedy=True, use_cache=use_cache)
        assert out.tokens.shape[1] == n_out
        return out

    grammar = policy.grammar  # the plan grammar (model.grammar_constrained) masks tokens at every step
    rates = {}
    for label, g_on in (("no grammar", False), ("with the plan grammar", True)):
        if g_on and grammar is None:
            continue
        policy.grammar = grammar if g_on else None
        assert torch.equal(run(True).tokens, run(False).tokens), "cached and recomputed greedy decoding differ"
        rates[label] = (args.batch * n_out / timed(lambda: run(True), args.repeats),
                        args.batch * n_out / timed(lambda: run(False), args.repeats))
    policy.grammar = grammar
    print(f"builtin model: {policy.num_parameters() / 1e6:.2f} M params, batch {args.batch}, prompt "
          f"{args.prompt_tokens} + {policy.shape.num_image_tokens} image tokens, {n_out} output tokens, "
          f"{args.threads} threads")
    for label, (cached_l, full_l) in rates.items():
        print(f"  {label}:")
        print(f"    KV-cached sample:   {cached_l:8.0f} tokens/s")
        print(f"    full recompute:     {full_l:8.0f} tokens/s  (encoder once, decoder re-run over the prefix each step)")
        print(f"    speed-up:           {cached_l / full_l:8.1f}x")
    cached, full = rates["no grammar"]
    if not args.no_hf:
        m = cfg.model
        layers = m.vit_layers + m.enc_layers + m.dec_layers
        hf, hf_params = hf_generate_tokens_per_s(tok.vocab_size, args.prompt_tokens + policy.shape.num_image_tokens,
                                                 n_out, args.batch, m.d_model, layers, m.n_heads, args.repeats)
        print(f"  transformers generate (random GPT-2, {hf_params / 1e6:.2f} M params, {layers} layers x "
              f"{m.d_model}, same context): {hf:8.0f} tokens/s; builtin cached / generate = {cached / hf:.2f}x")
    for label, (cached_l, full_l) in rates.items():
        name = "decode_kv_cache_tokens_per_s" + ("" if label == "no grammar" else "_grammar")
        print(json.dumps({"name": name, "value": round(cached_l, 1), "unit": "tokens/s",
                          "baseline": f"full recompute (same model, same run, {label})",
                          "baseline_value": round(full_l, 1), "ratio": round(cached_l / full_l, 2)}))


if __name__ == "__main__":
    main()
