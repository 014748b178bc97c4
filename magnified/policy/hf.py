"""The Hugging Face backend: PaliGemma (or any image-text-to-text model) plus a value head, same Policy API.

`python -m magnified.policy.hf make-tiny OUT` writes a tiny random PaliGemma sized to the project's tokenizer,
a local model for `model.backend=hf`.
"""
from __future__ import annotations

import argparse
import inspect
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from magnified.config import ConfigError, add_config_args, config_from_args
from magnified.inputs.tokenizer import TokenizerError, build_tokenizer
from magnified.policy.base import (ForwardOutput, Policy, SampleOutput, check_samples, finish_sample,
                                   pick_token)

HF_CONFIG_FILE = "hf_config.json"  # the transformers model config, saved beside model.safetensors
HF_POLICY_FILE = "hf_policy.json"  # image size/normalisation and the image placeholder id


@dataclass(frozen=True)
class ImageSpec:
    """How rasters become pixel_values: resized to size x size, then (x - mean) / std per channel."""

    size: int
    mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    std: tuple[float, float, float] = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class HFPrefix:
    """The decoder-only prefix [left padding; image placeholders; prompt; BOS], left-aligned to the end.

    input_ids, attention_mask, position_ids, token_type_ids (B, T) int64; pixel_values (B, 3, s, s).
    BOS is the last prefix token, so the logits at position T-1 predict the first plan token, as the
    built-in decoder's BOS does.
    """

    input_ids: torch.Tensor
    attention_mask: torch.Tensor
    position_ids: torch.Tensor
    token_type_ids: torch.Tensor
    pixel_values: torch.Tensor


def _transformers():
    try:
        import transformers
    except ImportError as e:  # the optional extra
        raise ImportError("model.backend = 'hf' needs transformers: pip install '.[hf]'") from e
    return transformers


class HFPolicy(Policy):
    """A transformers image-text-to-text model behind the Policy interface, with a value head.

    The vocabulary is the tokenizer's (logits are cut to its size); the image placeholder id may lie
    outside it, as PaliGemma allows.
    """

    backend = "hf"

    def __init__(self, model: nn.Module, image: ImageSpec, image_token_id: int, num_image_tokens: int,
                 vocab_size: int, bos_id: int, eos_id: int, pad_id: int):
        super().__init__()
        self.model = model
        self.image = image
        self.image_token_id, self.num_image_tokens = int(image_token_id), int(num_image_tokens)
        self._vocab_size, self.bos_id, self.eos_id, self.pad_id = int(vocab_size), int(bos_id), int(eos_id), int(pad_id)
        text_cfg = model.config.get_text_config()
        hidden = text_cfg.hidden_size
        self.value_head = nn.Sequential(nn.Linear(hidden, min(hidden, 256)), nn.Tanh(), nn.Linear(min(hidden, 256), 1))
        self.position_offset = 1 if model.config.model_type == "paligemma" else 0  # PaliGemma counts from 1
        self.uses_token_types = "token_type_ids" in inspect.signature(model.forward).parameters
        self.cache_kwarg = "cache" if "cache" in inspect.signature(model.forward).parameters else "past_key_values"

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_config(cls, cfg: Any, tokenizer: Any, checkpoint_dir: str | None = None) -> "HFPolicy":
        """From a checkpoint's saved HF config (random init; weights are loaded after), else from
        cfg.model.hf_model_path with its pretrained weights."""
        tf = _transformers()
        ckpt = Path(checkpoint_dir) if checkpoint_dir else None
        if ckpt is not None and (ckpt / HF_CONFIG_FILE).is_file():
            model = model_from_config_dict(json.loads((ckpt / HF_CONFIG_FILE).read_text()))
            spec = json.loads((ckpt / HF_POLICY_FILE).read_text())
            image = ImageSpec(spec["size"], tuple(spec["mean"]), tuple(spec["std"]))
            image_token_id = spec["image_token_id"]
        elif cfg.model.hf_model_path:
            path = cfg.model.hf_model_path
            model = tf.AutoModelForImageTextToText.from_pretrained(path)
            image, image_token_id = image_spec_from_pretrained(path, model.config)
        else:
            raise ValueError("model.backend = 'hf' needs model.hf_model_path (a local transformers model dir)")
        return cls.wrap(model, tokenizer, image=image, image_token_id=image_token_id)

    @classmethod
    def wrap(cls, model: nn.Module, tokenizer: Any, image: ImageSpec | None = None,
             image_token_id: int | None = None) -> "HFPolicy":
        """Wrap an already built transformers model (e.g. a tiny random PaliGemma in tests)."""
        conf = model.config
        vision = conf.vision_config
        num_image_tokens = getattr(conf.get_text_config(), "num_image_tokens", None) or \
            (vision.image_size // vision.patch_size) ** 2
        image = image or ImageSpec(vision.image_size)
        image_token_id = getattr(conf, "image_token_id", None) if image_token_id is None else image_token_id
        if image_token_id is None:
            raise ValueError(f"{type(model).__name__} config has no image_token_id")
        return cls(model, image, image_token_id, num_image_tokens, tokenizer.vocab_size,
                   tokenizer.bos_id, tokenizer.eos_id, tokenizer.pad_id)

    def init_value_head(self) -> None:
        """The wrapped model's own init: normal(0, initializer_range) weights, zero biases."""
        std = float(getattr(self.model.config.get_text_config(), "initializer_range", 0.02))
        for m in self.value_head.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=std)
                nn.init.zeros_(m.bias)

    def extra_files(self) -> dict[str, bytes]:
        spec = {"size": self.image.size, "mean": list(self.image.mean), "std": list(self.image.std),
                "image_token_id": self.image_token_id}
        return {HF_CONFIG_FILE: self.model.config.to_json_string().encode(),
                HF_POLICY_FILE: json.dumps(spec).encode()}

    @property
    def vocab_size(self) -> int:
        return self._vocab_size

    # ------------------------------------------------------------------ inputs

    def pixel_values(self, images: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 -> (B, 3, s, s) normalised, in the model's dtype."""
        x = images.float().permute(0, 3, 1, 2) / 255.0  # (B, 3, H, W)
        if x.shape[-1] != self.image.size or x.shape[-2] != self.image.size:
            x = F.interpolate(x, size=(self.image.size, self.image.size), mode="bilinear", align_corners=False)
        mean = x.new_tensor(self.image.mean).view(1, 3, 1, 1)
        std = x.new_tensor(self.image.std).view(1, 3, 1, 1)
        return ((x - mean) / std).to(self.model.dtype)  # (B, 3, s, s)

    def encode(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor) -> HFPrefix:
        """Build the left-padded prefix; the vision tower runs in the first model call."""
        B, P = prompt_ids.shape
        dev = prompt_ids.device
        mask = prompt_mask.bool()
        lengths = mask.sum(dim=1)  # (B,)
        T = self.num_image_tokens + P + 1
        # Right-aligned: row b holds T - len_b - N - 1 pads, then N image ids, its prompt, BOS.
        ids = torch.full((B, T), self.pad_id, dtype=torch.long, device=dev)  # (B, T)
        keep = torch.zeros((B, T), dtype=torch.bool, device=dev)  # (B, T)
        col = torch.arange(T, device=dev)[None, :]  # (1, T)
        start = (P - lengths)[:, None]  # (B, 1) first image column
        is_image = (col >= start) & (col < start + self.num_image_tokens)  # (B, T)
        ids[is_image] = self.image_token_id
        is_prompt = (col >= start + self.num_image_tokens) & (col < T - 1)  # (B, T)
        ids[is_prompt] = prompt_ids[mask]  # row-major order keeps each row's tokens in order
        ids[:, -1] = self.bos_id
        keep |= is_image | is_prompt
        keep[:, -1] = True
        attn = keep.long()  # (B, T)
        return HFPrefix(input_ids=ids, attention_mask=attn, position_ids=self._positions(attn),
                        token_type_ids=torch.zeros_like(ids), pixel_values=self.pixel_values(images))

    def _positions(self, attention_mask: torch.Tensor) -> torch.Tensor:
        return (attention_mask.cumsum(dim=1) - 1).clamp(min=0) + self.position_offset  # (B, T)

    def _call(self, ids: torch.Tensor, attn: torch.Tensor, pos: torch.Tensor, types: torch.Tensor,
              pixel_values: torch.Tensor | None, cache: Any = None, logits_to_keep: int = 0,
              hidden: bool = False) -> Any:
        kwargs = dict(input_ids=ids, attention_mask=attn, position_ids=pos, use_cache=cache is not False,
                      logits_to_keep=logits_to_keep, output_hidden_states=hidden)
        if pixel_values is not None:
            kwargs["pixel_values"] = pixel_values
        if self.uses_token_types:
            kwargs["token_type_ids"] = types
        if cache not in (None, False):
            kwargs[self.cache_kwarg] = cache
        return self.model(**kwargs)

    @staticmethod
    def _cache_of(out: Any) -> Any:
        return getattr(out, "cache", None) if getattr(out, "cache", None) is not None else out.past_key_values

    # ------------------------------------------------------------------ forward / sample

    def forward(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
                target_ids: torch.Tensor, constrained: bool = True) -> ForwardOutput:  # no constraint here
        pre = self.encode(images, prompt_ids, prompt_mask)
        B, L = target_ids.shape
        ids = torch.cat([pre.input_ids, target_ids[:, :-1]], dim=1)  # (B, T + L - 1)
        attn = torch.cat([pre.attention_mask, torch.ones_like(target_ids[:, :-1])], dim=1)
        types = torch.cat([pre.token_type_ids, torch.ones_like(target_ids[:, :-1])], dim=1)
        out = self._call(ids, attn, self._positions(attn), types, pre.pixel_values, cache=False,
                         logits_to_keep=L, hidden=True)
        hidden = out.hidden_states[-1][:, -L:]  # (B, L, D): prefix BOS .. last target input
        logits = out.logits[:, -L:, :self.vocab_size]  # (B, L, V)
        values = self.value_head(hidden.to(self.value_head[0].weight.dtype)).squeeze(-1)  # (B, L)
        return ForwardOutput(logits=logits, values=values, hidden=hidden)

    @torch.no_grad()
    def sample(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
               max_new_tokens: int, temperature: float = 1.0, greedy: bool = False,
               generator: torch.Generator | None = None, use_cache: bool = True,
               median: bool = False, samples: int = 1) -> SampleOutput:
        K = check_samples(samples)
        pre = self.encode(images, prompt_ids, prompt_mask)
        ids, attn, types = pre.input_ids, pre.attention_mask, pre.token_type_ids
        out = self._call(ids, attn, pre.position_ids, types, pre.pixel_values,
                         cache=None if use_cache else False, logits_to_keep=1)  # prefill: vision + prefix, once
        if K > 1:  # row b * K + j continues input b: the prefill's logits and KV cache are expanded
            ids, attn, types = (t.repeat_interleave(K, 0) for t in (ids, attn, types))
            out.logits = out.logits.repeat_interleave(K, 0)
            if use_cache:
                self._cache_of(out).batch_repeat_interleave(K)
            else:  # the full recompute re-reads the images at every step
                pre = replace(pre, input_ids=ids, pixel_values=pre.pixel_values.repeat_interleave(K, 0))
        B = ids.shape[0]
        done = torch.zeros(B, dtype=torch.bool, device=ids.device)  # (B,)
        tokens, logprobs = [], []
        for t in range(max_new_tokens):
            token, logprob = pick_token(out.logits[:, -1, :self.vocab_size], temperature, greedy, generator)
            token = token.masked_fill(done, self.pad_id)  # (B,)
            tokens.append(token)
            logprobs.append(logprob)
            done = done | (token == self.eos_id)
            if bool(done.all()) or t == max_new_tokens - 1:
                break
            attn = torch.cat([attn, attn.new_ones(B, 1)], dim=1)  # (B, T + t + 1)
            types = torch.cat([types, types.new_ones(B, 1)], dim=1)
            pos = self._positions(attn)
            if use_cache:  # one new token against the model's own KV cache
                out = self._call(token[:, None], attn, pos[:, -1:], types[:, -1:], None,
                                 cache=self._cache_of(out), logits_to_keep=1)
            else:  # full recompute of vision tower and sequence
                ids = torch.cat([pre.input_ids, torch.stack(tokens, dim=1)], dim=1)
                out = self._call(ids, attn, pos, types, pre.pixel_values, cache=False, logits_to_keep=1)
        return finish_sample(tokens, logprobs, self.eos_id, self.pad_id)


def model_from_config_dict(config: dict) -> nn.Module:
    """A randomly initialised transformers image-text-to-text model from its config dict."""
    tf = _transformers()
    config = dict(config)
    conf = tf.AutoConfig.for_model(config.pop("model_type"), **config)
    return tf.AutoModelForImageTextToText.from_config(conf)


def image_spec_from_pretrained(path: str, model_config: Any) -> tuple[ImageSpec, int]:
    """Image size and normalisation from the model dir's image processor (SigLIP defaults otherwise)."""
    tf = _transformers()
    size = model_config.vision_config.image_size
    mean, std = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
    try:
        proc = tf.AutoImageProcessor.from_pretrained(path)
        mean, std = tuple(proc.image_mean), tuple(proc.image_std)
    except (OSError, ValueError, AttributeError, TypeError):
        pass
    return ImageSpec(size, mean, std), model_config.image_token_id


# ----------------------------------------------------------------------------- a tiny model for tests and trials


def tiny_paligemma(vocab_size: int, seed: int = 0) -> nn.Module:
    """A randomly initialised PaliGemma: 1-layer SigLIP (32 px, 8 px patches -> 16 image tokens) and a
    2-layer Gemma of width 32; the image placeholder id lies just past the text vocabulary, as PaliGemma allows."""
    tf = _transformers()
    vision = {"model_type": "siglip_vision_model", "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1,
              "num_attention_heads": 2, "image_size": 32, "patch_size": 8, "vision_use_head": False}
    text = {"model_type": "gemma", "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
            "num_attention_heads": 2, "num_key_value_heads": 1, "head_dim": 16, "vocab_size": vocab_size}
    conf = tf.PaliGemmaConfig(vision_config=vision, text_config=text, image_token_index=vocab_size, projection_dim=32,
                              hidden_size=32, vocab_size=vocab_size)
    with torch.random.fork_rng(devices=[]):  # seeded without touching the caller's random state
        torch.manual_seed(seed)
        return tf.PaliGemmaForConditionalGeneration(conf)


def make_tiny(out: str | Path, tokenizer: Any, seed: int = 0) -> Path:
    """Save tiny_paligemma(tokenizer's vocabulary) to `out` (config.json, model.safetensors) with the
    tokenizer's tokenizer.json beside it; load it with model.backend=hf, model.hf_model_path=out."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    tiny_paligemma(tokenizer.vocab_size, seed).save_pretrained(str(out))
    tokenizer.save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m magnified.policy.hf", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    tiny = sub.add_parser("make-tiny", help="write a tiny random PaliGemma sized to the configured tokenizer")
    tiny.add_argument("out", metavar="OUT", help="directory to write (created)")
    tiny.add_argument("--seed", type=int, default=0, help="initialisation seed")
    add_config_args(tiny)
    args = parser.parse_args(argv)
    try:
        tokenizer = build_tokenizer(config_from_args(args).tokenizer)
        out = make_tiny(args.out, tokenizer, args.seed)
    except (ConfigError, TokenizerError, ImportError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}: a tiny random PaliGemma, vocabulary {tokenizer.vocab_size}; train it with\n"
          f"  python -m learner --stage sft --set model.backend=hf --set model.hf_model_path={out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
