"""SFT training throughput: tokens/s and achieved FLOP/s as a share of this machine's torch matmul FLOP/s;
with --nproc N, N data-parallel gloo ranks under torchrun against 1 process on the same global batch."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import torch
import torch.distributed as dist
from torch.utils.flop_counter import FlopCounterMode

from magnified.config import load_config
from magnified.inputs.tokenizer import build_tokenizer
from magnified.policy.base import sft_loss
from magnified.policy.registry import build_policy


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


class Logits(torch.nn.Module):
    """The SFT forward as one module for DDP: unconstrained logits only (the value head takes no part)."""

    def __init__(self, policy: torch.nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, images, prompt, pmask, target):
        return self.policy(images, prompt, pmask, target, constrained=False).logits


def sft_step_s(cfg, B: int, args, ddp: bool) -> float:
    """Mean seconds per SFT step (forward, backward, clip, AdamW) on a random batch of B; with ddp, this rank's
    share of a DistributedDataParallel step over the torchrun process group."""
    tok = build_tokenizer(cfg.tokenizer)
    torch.manual_seed(0)
    policy = build_policy(cfg, tok, device="cpu").train()
    model = torch.nn.parallel.DistributedDataParallel(Logits(policy), find_unused_parameters=True) if ddp else Logits(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    px = cfg.raster.raster_px
    images = torch.randint(0, 256, (B, px, px, 3), dtype=torch.uint8)
    prompt = torch.randint(4, tok.vocab_size, (B, args.prompt_tokens))
    target = torch.randint(4, tok.vocab_size, (B, args.target_tokens))
    pmask, tmask = torch.ones_like(prompt, dtype=torch.bool), torch.ones_like(target, dtype=torch.bool)

    def step() -> None:
        loss = sft_loss(model(images, prompt, pmask, target), target, tmask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()

    for _ in range(2):  # warm-up
        step()
    t = time.perf_counter()
    for _ in range(args.steps):
        step()
    return (time.perf_counter() - t) / args.steps


def data_parallel(args, cfg) -> None:
    """--nproc N: the same global batch on 1 process (args.threads threads) and on N torchrun gloo ranks
    (args.threads // N threads each), in one run; prints target tokens/s of each and their ratio."""
    B, n = args.batch or cfg.sft.batch_size, args.nproc
    if B % n:
        raise SystemExit(f"error: batch {B} does not split over {n} ranks, --nproc")
    one = sft_step_s(cfg, B, args, ddp=False)
    threads = max(1, args.threads // n)
    worker = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(n), __file__,
              "--rank-worker", "--batch", str(B // n), "--threads", str(threads), "--steps", str(args.steps),
              "--prompt-tokens", str(args.prompt_tokens), "--target-tokens", str(args.target_tokens),
              *(["--config", args.config] if args.config else []), *[x for kv in args.set for x in ("--set", kv)]]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    done = subprocess.run(worker, capture_output=True, text=True, env=env, check=False)
    if done.returncode:
        raise SystemExit(f"error: torchrun failed:\n{done.stderr[-3000:]}")
    many = json.loads(done.stdout.strip().splitlines()[-1])["step_s"]
    rate_one, rate_many = B * args.target_tokens / one, B * args.target_tokens / many
    print(f"SFT, global batch {B} x {args.target_tokens} target tokens, {args.steps} steps, gloo on CPU")
    print(f"  1 process, {args.threads} threads: {one:.3f} s/step -> {rate_one:,.0f} target tokens/s")
    print(f"  {n} ranks, {threads} thread(s) each: {many:.3f} s/step -> {rate_many:,.0f} target tokens/s")
    print(json.dumps({"name": "sft_ddp_target_tokens_per_s", "value": round(rate_many, 1), "unit": "tokens/s",
                      "baseline": f"1 process, {args.threads} threads, same global batch, same run",
                      "baseline_value": round(rate_one, 1), "ratio": round(rate_many / rate_one, 3), "nproc": n}))


def rank_worker(args, cfg) -> None:
    """One torchrun rank of --nproc: its share of the batch; rank 0 prints the slowest rank's step time."""
    dist.init_process_group("gloo")
    step_s = torch.tensor([sft_step_s(cfg, args.batch, args, ddp=True)])
    dist.all_reduce(step_s, op=dist.ReduceOp.MAX)
    if dist.get_rank() == 0:
        print(json.dumps({"step_s": float(step_s)}))
    dist.barrier()  # both ranks are done with the group before either tears it down
    dist.destroy_process_group()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", default=None)
    p.add_argument("--batch", type=int, default=None, help="default: sft.batch_size")
    p.add_argument("--prompt-tokens", type=int, default=150)
    p.add_argument("--target-tokens", type=int, default=81, help="16 waypoints x 5 tokens + EOS")
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable")
    p.add_argument("--nproc", type=int, default=1, help="N > 1: N data-parallel gloo ranks against 1 process")
    p.add_argument("--rank-worker", action="store_true", help=argparse.SUPPRESS)  # one rank, started by --nproc
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.set)
    if args.rank_worker or args.nproc > 1:
        return rank_worker(args, cfg) if args.rank_worker else data_parallel(args, cfg)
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
