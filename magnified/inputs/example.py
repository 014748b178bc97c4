"""Scene -> model inputs (raster, prompt ids) and SFT targets: the one place this happens."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from magnified.config import Config
from magnified.inputs.prompt import build_prompt
from magnified.inputs.raster import render
from magnified.types.scene import Scene
from magnified.inputs.tokenizer import Tokenizer
from magnified.inputs.codec import encode_plan, future_waypoints


@dataclass(frozen=True)
class Example:
    """One scene at its current time, ready for the model.

    scenario_id, time_index   where it came from
    raster            (H, W, 3) uint8 RGB BEV raster (magnified.inputs.raster)
    prompt            prompt text (magnified.inputs.prompt)
    prompt_ids        (P,) int64, P <= model.max_prompt_tokens; no special tokens
    prompt_truncated  whether the prompt had more tokens than max_prompt_tokens
    target_xy         (N, 2) float64 [m] the SDC's logged future at trajectory.output_hz, ego frame
    target_valid      (N,) bool; invalid waypoints are filled (see fill_invalid) in the text
    target_text       encode_plan(filled target_xy)
    target_ids        (L,) int64: target_text's tokens followed by EOS (the decoder prepends BOS)
    """

    scenario_id: str
    time_index: int
    raster: np.ndarray
    prompt: str
    prompt_ids: np.ndarray
    prompt_truncated: bool
    target_xy: np.ndarray
    target_valid: np.ndarray
    target_text: str
    target_ids: np.ndarray

    def validate(self) -> None:
        if self.raster.dtype != np.uint8 or self.raster.ndim != 3 or self.raster.shape[2] != 3:
            raise ValueError(f"Example.raster must be (H, W, 3) uint8, got {self.raster.shape} {self.raster.dtype}")
        if self.prompt_ids.ndim != 1 or self.target_ids.ndim != 1:
            raise ValueError("Example.prompt_ids and target_ids must be 1-D")
        if self.target_xy.shape != (len(self.target_valid), 2):
            raise ValueError(f"Example.target_xy must be (N, 2) with N = {len(self.target_valid)}")


def fill_invalid(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N, 2) waypoints with invalid ones filled: linear in time between valid neighbours, held
    at the nearest valid one beyond the ends, and (0, 0) (the ego at t0) when none is valid."""
    if valid.all():
        return xy
    if not valid.any():
        return np.zeros_like(xy)
    k = np.arange(len(xy))
    return np.stack([np.interp(k, k[valid], xy[valid, 0]), np.interp(k, k[valid], xy[valid, 1])], axis=-1)


def make_example(scene: Scene, cfg: Config, tokenizer: Tokenizer, with_target: bool = True) -> Example:
    """The model's inputs and SFT target for `scene` at scene.current_time_index.

    with_target=False (planning a live scene, which has no logged future) leaves the target empty:
    target_xy (0, 2), target_valid (0,), target_text "", target_ids (0,).
    """
    raster = render(scene, cfg.raster)  # (H, W, 3)
    prompt = build_prompt(scene, cfg.prompt)
    ids = np.asarray(tokenizer.encode(prompt).ids, np.int64)  # (P',)
    max_prompt = cfg.model.max_prompt_tokens
    if with_target:
        target_xy, target_valid = future_waypoints(scene, cfg.trajectory)  # (N, 2), (N,)
        target_text = encode_plan(fill_invalid(target_xy, target_valid))
        target_ids = np.asarray(tokenizer.encode(target_text).ids + [tokenizer.eos_id], np.int64)  # (L,)
    else:
        target_xy, target_valid, target_text = np.zeros((0, 2)), np.zeros(0, bool), ""
        target_ids = np.zeros(0, np.int64)
    return Example(
        scenario_id=scene.scenario_id, time_index=int(scene.current_time_index), raster=raster, prompt=prompt,
        prompt_ids=ids[:max_prompt], prompt_truncated=len(ids) > max_prompt,
        target_xy=target_xy, target_valid=target_valid, target_text=target_text, target_ids=target_ids)


def collate(examples: list[Example], pad_id: int) -> dict[str, np.ndarray]:
    """Stack examples, right-padding token ids with pad_id.

    images (B, H, W, 3) uint8; prompt_ids (B, P) int64, prompt_mask (B, P) bool;
    target_ids (B, L) int64, target_mask (B, L) bool (True on real tokens, EOS included);
    target_xy (B, N, 2) float64 [m], target_valid (B, N) bool.
    """
    if not examples:
        raise ValueError("collate needs at least one example")

    def pad(seqs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        width = max(len(s) for s in seqs)
        ids = np.full((len(seqs), width), pad_id, np.int64)  # (B, width)
        mask = np.zeros((len(seqs), width), bool)
        for i, s in enumerate(seqs):
            ids[i, :len(s)] = s
            mask[i, :len(s)] = True
        return ids, mask

    prompt_ids, prompt_mask = pad([e.prompt_ids for e in examples])
    target_ids, target_mask = pad([e.target_ids for e in examples])
    return {
        "images": np.stack([e.raster for e in examples]),  # (B, H, W, 3)
        "prompt_ids": prompt_ids, "prompt_mask": prompt_mask,
        "target_ids": target_ids, "target_mask": target_mask,
        "target_xy": np.stack([e.target_xy for e in examples]),  # (B, N, 2)
        "target_valid": np.stack([e.target_valid for e in examples]),  # (B, N)
    }
