"""SFT training throughput: tokens/s and achieved FLOP/s as a share of this machine's torch matmul FLOP/s."""
from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from magnified.config import load_config
from magnified.policy.base import sft_loss
from magnified.policy.registry import build_policy
from magnified.inputs.tokenizer import build_tokenizer


def matmul_flops_per_s(n: int, seconds: float) -> float:
    """Float32 n x n matmul FLOP/s, the best of repeated timings over about `seconds`."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best, end = float("inf"), time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default=None)
    p.add_argument("--batch", type=int, default=None, help="default: sft.batch_size")
    p.add_argument("--prompt-tokens", type=int, default=150)
    p.add_argument("--target-tokens", type=int, default=81, help="16 waypoints x 5 tokens + EOS")
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.set)
    tok = build_tokenizer(cfg.tokenizer)
    B = args.batch or cfg.sft.batch_size
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu").train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    px = cfg.raster.raster_px
    images = torch.randint(0, 256, (B, px, px, 3), dtype=torch.uint8)
    prompt = torch.randint(4, tok.vocab_size, (B, args.prompt_tokens))
    pmask = torch.ones_like(prompt, dtype=torch.bool)
    target = torch.randint(4, tok.vocab_size, (B, args.target_tokens))
    tmask = torch.ones_like(target, dtype=torch.bool)

    def step() -> None:
        loss = sft_loss(policy(images, prompt, pmask, target, constrained=False).logits, target, tmask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    counter = FlopCounterMode(display=False)
    with counter:
        step()  # also the warm-up
    flops = counter.get_total_flops()  # matmul/conv/attention FLOPs of forward + backward
    step()
    t = time.perf_counter()
    for _ in range(args.steps):
        step()
    dt = (time.perf_counter() - t) / args.steps
    peak = matmul_flops_per_s(1024, 2.0)
    n_img = policy.shape.num_image_tokens
    tokens = B * (n_img + args.prompt_tokens + args.target_tokens)
    achieved = flops / dt
    print(f"builtin model {policy.num_parameters() / 1e6:.2f} M params; batch {B} x ({n_img} image + "
          f"{args.prompt_tokens} prompt + {args.target_tokens} target tokens); {args.threads} threads")
    print(f"  SFT step: {dt:.3f} s  ->  {B * args.target_tokens / dt:,.0f} target tokens/s, "
          f"{tokens / dt:,.0f} processed tokens/s")
    print(f"  {flops / 1e9:.1f} GFLOP per step -> {achieved / 1e9:.1f} GFLOP/s; "
          f"torch 1024^2 fp32 matmul: {peak / 1e9:.1f} GFLOP/s; share {achieved / peak:.1%}")
    print(json.dumps({"name": "sft_train_flops_per_s", "value": round(achieved / 1e9, 2), "unit": "GFLOP/s",
                      "baseline": "torch fp32 1024x1024 matmul, same run", "baseline_value": round(peak / 1e9, 2),
                      "ratio": round(achieved / peak, 3), "step_s": round(dt, 3),
                      "target_tokens_per_s": round(B * args.target_tokens / dt, 1)}))


if __name__ == "__main__":
    main()
