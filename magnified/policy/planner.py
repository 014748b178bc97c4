"""Scenes -> model inputs -> sampled text -> waypoints: the one planning path shared by actors and evaluator."""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from magnified.config import Config
from magnified.inputs.example import collate, make_example
from magnified.types.scene import Scene
from magnified.inputs.codec import align_tokens, check_plausible, decode_plan
from magnified.policy.base import PlanResult
from magnified.policy.loading import load_checkpoint


def output_offsets(tokenizer, ids: list[int]) -> tuple[str, np.ndarray]:
    """Decoded text and each token's character span, for any tokenizer (prefix decoding)."""
    if hasattr(tokenizer, "decode_with_offsets"):
        text, offsets = tokenizer.decode_with_offsets(ids)
        return text, np.asarray(offsets, dtype=np.int64).reshape(-1, 2)
    spans, prev = [], 0
    for i in range(len(ids)):
        n = len(tokenizer.decode(ids[: i + 1]))
        spans.append((prev, max(n, prev)))
        prev = max(n, prev)
    return tokenizer.decode(ids), np.asarray(spans, dtype=np.int64).reshape(-1, 2)


def pad_plan(xy: np.ndarray, num_waypoints: int) -> np.ndarray:
    """(K, 2) parsed waypoints -> (N, 2), holding the last point (origin when nothing parsed)."""
    out = np.zeros((num_waypoints, 2))
    k = min(len(xy), num_waypoints)
    out[:k] = xy[:k]
    if 0 < k < num_waypoints:
        out[k:] = xy[k - 1]
    return out


class ModelPlanner:
    """Plans with a policy: `plan(scenes)` samples one text plan per scene and decodes it (a Planner)."""

    uses_log = False  # it sees the observation of the simulated past, never the log's future

    def __init__(self, policy, tokenizer, cfg: Config):
        self.policy, self.tokenizer, self.cfg = policy, tokenizer, cfg

    @torch.no_grad()
    def plan(self, scenes: list[Scene], greedy: bool | None = None, temperature: float | None = None,
             generator: torch.Generator | None = None, samples: int = 1) -> list[PlanResult]:
        """`samples` = K plans per scene: result i * K + j is plan j of scene i; each scene is rasterised
        and encoded once, and its K plans share the raster and prompt arrays."""
        cfg = self.cfg
        greedy = cfg.eval.greedy if greedy is None else greedy
        temperature = cfg.rl.temperature if temperature is None else temperature
        examples = [make_example(s, cfg, self.tokenizer, with_target=False) for s in scenes]
        batch = collate(examples, self.tokenizer.pad_id)
        dev = self.policy.device
        out = self.policy.sample(
            torch.from_numpy(batch["images"]).to(dev),
            torch.from_numpy(batch["prompt_ids"]).to(dev),
            torch.from_numpy(batch["prompt_mask"]).to(dev),
            max_new_tokens=cfg.model.max_output_tokens, temperature=temperature, greedy=greedy,
            generator=generator, median=greedy and cfg.eval.median, samples=samples,
        )
        tokens, logprobs, mask = (out.tokens.cpu().numpy(), out.logprobs.float().cpu().numpy(),
                                  out.mask.cpu().numpy())
        n = cfg.trajectory.num_waypoints
        max_step = cfg.trajectory.max_speed_mps / cfg.trajectory.output_hz
        results = []
        for i in range(len(examples) * samples):
            ex = examples[i // samples]
            length = int(mask[i].sum())
            ids = tokens[i, :length]
            text_ids = [int(t) for t in ids if t != self.tokenizer.eos_id]
            text, offsets = output_offsets(self.tokenizer, text_ids)
            if length > len(text_ids):  # EOS: an empty span at the end of the text
                offsets = np.concatenate([offsets, [[len(text), len(text)]]]).astype(np.int64)
            decoded = check_plausible(decode_plan(text, n), max_step)
            alignment = align_tokens(decoded, offsets, n)
            results.append(PlanResult(
                xy=pad_plan(decoded.xy, n), hz=cfg.trajectory.output_hz, num_parsed=int(min(len(decoded.xy), n)),
                parse_ok=decoded.status == "ok", decoded=decoded, alignment=alignment, text=text,
                tokens=ids.astype(np.int64), logprobs=logprobs[i, :length].astype(np.float32),
                offsets=offsets, raster=ex.raster, prompt_ids=np.asarray(ex.prompt_ids, np.int64),
            ))
        return results


def load_planner(checkpoint_dir: str, cfg: Config | None = None, device: str | None = None) -> ModelPlanner:
    """A ModelPlanner from a checkpoint directory; the checkpoint's own config is used when cfg is None.

    Given a cfg, its eval and rl sections (greedy, temperature) override the checkpoint's, while the
    model inputs (raster, prompt, trajectory, tokenizer) always come from the checkpoint.
    """
    loaded = load_checkpoint(checkpoint_dir, device=device)
    policy, tokenizer, ckpt_cfg = loaded.policy, loaded.tokenizer, loaded.cfg
    policy.eval()
    if cfg is not None:
        ckpt_cfg = dataclasses.replace(ckpt_cfg, eval=cfg.eval, rl=dataclasses.replace(ckpt_cfg.rl, temperature=cfg.rl.temperature))
    return ModelPlanner(policy, tokenizer, ckpt_cfg)
