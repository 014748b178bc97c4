"""How much of a policy gradient is signal? Cosines between the gradients of disjoint sets of rollouts.

`python -m experiments.gradient_noise --init CKPT RUN/rollouts` computes the RLFT policy-gradient term
(the learner's own loss, `rl.*` from --config/--set, importance weights included) on consecutive chunks of archived rollouts, all at
the weights of CKPT, then the cosine between the summed gradients of neighbouring sets of 1, 2, 4, ...
chunks. If each rollout's gradient is a shared direction s plus independent noise of variance
sigma^2, two sets of B rollouts have cosine B*c / (1 + B*c) with c = |s|^2 / sigma^2; the command
prints c as each row implies it. Near 0 at the learner's batch size means each step is mostly noise;
B*c at the run's whole rollout count says how much signal the run adds up to.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from magnified.config import add_config_args, config_from_args, rlft_config
from magnified.errors import add_debug_flag, run_command
from magnified.io.archive import iter_archive
from magnified.policy.loading import load_checkpoint
from magnified.rl.batch import rollouts_to_batch
from magnified.rl.diagnostics import grad_cosine
from magnified.rl.update import RLFTLearner, frozen_copy, reset_value_head


def chunk_gradients(learner: RLFTLearner, rollouts: list, chunk: int, pad_id: int, progress=print) -> list:
    """The policy-gradient term's gradient (policy parameters) of each consecutive chunk of `chunk` rollouts."""
    out = []
    for i in range(len(rollouts) // chunk):
        b = rollouts_to_batch(rollouts[i * chunk:(i + 1) * chunk], pad_id)
        shared, ref_logits = learner.reference_pass(b, warming=False)
        logits, values = learner.train_forward(b.images, b.prompt_ids, b.prompt_mask, b.actions, **shared)
        loss = learner.loss(logits, ref_logits, values, b)
        learner.optimizer.zero_grad(set_to_none=True)
        loss.pg_rows.sum().backward()
        out.append([torch.zeros_like(p) if p.grad is None else p.grad.detach().clone() for p in learner.policy_params])
        progress(f"chunk {i + 1}/{len(rollouts) // chunk}: gradient norm {norm(out[-1]):.3f}")
    return out


def norm(grads: list[torch.Tensor]) -> float:
    return sum(float((g.double() ** 2).sum()) for g in grads) ** 0.5


def cosines_by_size(grads: list, chunk: int) -> list[dict]:
    """For sets of n = 1, 2, 4, ... chunks: the cosines of neighbouring sets, their mean and the implied c."""
    rows, n = [], 1
    while 2 * n <= len(grads):
        total = lambda gs: [sum(x) for x in zip(*gs)]  # noqa: E731
        cs = [grad_cosine(total(grads[j:j + n]), total(grads[j + n:j + 2 * n]))
              for j in range(0, len(grads) - 2 * n + 1, 2 * n)]
        mean, b = float(np.mean(cs)), n * chunk
        rows.append({"rollouts": b, "pairs": len(cs), "cosines": cs, "mean": mean,
                     "implied_c": mean / (b * (1 - mean)) if mean < 1 else float("inf")})
        n *= 2
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.gradient_noise", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("archive", help="an archive file, RUN/rollouts or RUN (rollouts in archive order)")
    p.add_argument("--init", required=True, help="checkpoint whose weights the gradients are taken at")
    p.add_argument("--chunk", type=int, default=64, help="rollouts per chunk (default 64, the learner's batch)")
    p.add_argument("--chunks", type=int, default=32, help="chunks to use, a power of 2 gives every size (default 32)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    add_config_args(p)
    add_debug_flag(p)
    args = p.parse_args(argv)
    if args.chunk < 1 or args.chunks < 2:
        p.error("--chunk must be at least 1 and --chunks at least 2")
    cli = config_from_args(args)
    torch.manual_seed(cli.rl.seed)
    ck = load_checkpoint(args.init)
    cfg = rlft_config(ck.cfg, cli)
    policy = ck.policy
    reference = frozen_copy(policy)
    reset_value_head(policy)
    learner = RLFTLearner(policy, reference, cfg, tokenizer=ck.tokenizer)
    rollouts = []
    for r in iter_archive(args.archive, strict=True):
        rollouts.append(r)
        if len(rollouts) == args.chunk * args.chunks:
            break
    if len(rollouts) < 2 * args.chunk:
        raise SystemExit(f"error: {args.archive}: {len(rollouts)} rollouts, fewer than 2 chunks of {args.chunk}")
    grads = chunk_gradients(learner, rollouts, args.chunk, ck.tokenizer.pad_id,
                            progress=lambda m: print(m, file=sys.stderr, flush=True))
    rows = cosines_by_size(grads, args.chunk)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{len(rollouts)} rollouts of {args.archive} at {args.init}, rl.baseline = {cfg.rl.baseline}")
    print(f"{'rollouts per set':>16} {'pairs':>6} {'mean cosine':>12} {'implied c':>10}")
    for r in rows:
        print(f"{r['rollouts']:16d} {r['pairs']:6d} {r['mean']:+12.4f} {r['implied_c']:10.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
