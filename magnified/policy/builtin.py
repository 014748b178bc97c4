"""The built-in PaLI-style planner: ViT patches + prompt encoder, cross-attending decoder, value head."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from magnified.inputs.grammar import PlanGrammar
from magnified.policy.base import (ForwardOutput, Policy, SampleOutput, SharedPass, check_samples, distinct_rows,
                                   finish_sample, median_token, pick_token)


@dataclass(frozen=True)
class BuiltinShape:
    """Sizes of the built-in model. Images are raster_px x raster_px x 3 uint8; patches patch_px^2."""

    vocab_size: int
    bos_id: int
    eos_id: int
    pad_id: int
    raster_px: int = 128
    d_model: int = 128
    n_heads: int = 4
    enc_layers: int = 3
    dec_layers: int = 3
    vit_layers: int = 2
    patch_px: int = 16
    mlp_ratio: int = 4
    dropout: float = 0.0
    max_prompt_tokens: int = 320
    max_output_tokens: int = 120

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads:
            raise ValueError(f"model.d_model={self.d_model} must be divisible by model.n_heads={self.n_heads}")
        if self.raster_px % self.patch_px:
            raise ValueError(f"raster.raster_px={self.raster_px} must be divisible by model.patch_px={self.patch_px}")

    @property
    def num_image_tokens(self) -> int:
        return (self.raster_px // self.patch_px) ** 2


@dataclass(frozen=True)
class EncoderMemory:
    """What the decoder cross-attends to: states (B, S, D) float, mask (B, S) bool (True = real token).

    S = num_image_tokens + P. Image tokens are always real; prompt padding is masked.
    """

    states: torch.Tensor
    mask: torch.Tensor


# rl.freeze: the top-level modules each frozen part holds. The prompt encoder reads the token table,
# so freezing it freezes the decoder's input embedding too.
VISION_PARTS = ("patch_embed", "image_pos", "vit", "vit_ln")
FROZEN_PARTS = {"vision": VISION_PARTS,
                "encoder": VISION_PARTS + ("tok_emb", "prompt_pos", "encoder", "enc_ln")}


# ----------------------------------------------------------------------------- blocks


class Attention(nn.Module):
    """Multi-head attention; keys/values may come from the same sequence, a cache or the encoder."""

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.dropout = dropout

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        B, T, D = x.shape
        return x.view(B, T, self.n_heads, D // self.n_heads).transpose(1, 2)  # (B, nh, T, hs)

    def project_kv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, S, D) -> k, v (B, nh, S, hs)."""
        k, v = self.kv(x).chunk(2, dim=-1)  # (B, S, D) each
        return self._heads(k), self._heads(v)

    def forward(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                attn_mask: torch.Tensor | None = None, is_causal: bool = False) -> torch.Tensor:
        B, T, D = x.shape
        q = self._heads(self.q(x))  # (B, nh, T, hs)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, is_causal=is_causal,
                                           dropout_p=self.dropout if self.training else 0.0)  # (B, nh, T, hs)
        return self.proj(y.transpose(1, 2).reshape(B, T, D))  # (B, T, D)


class MLP(nn.Module):
    def __init__(self, d_model: int, ratio: int, dropout: float):
        super().__init__()
        self.fc = nn.Linear(d_model, ratio * d_model)
        self.proj = nn.Linear(ratio * d_model, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.proj(F.gelu(self.fc(x), approximate="tanh")))  # (B, T, D)


class EncoderBlock(nn.Module):
    """Pre-LN bidirectional self-attention block; padded keys are masked out."""

    def __init__(self, s: BuiltinShape):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(s.d_model), nn.LayerNorm(s.d_model)
        self.attn = Attention(s.d_model, s.n_heads, s.dropout)
        self.mlp = MLP(s.d_model, s.mlp_ratio, s.dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        h = self.ln1(x)  # (B, S, D)
        k, v = self.attn.project_kv(h)  # (B, nh, S, hs)
        x = x + self.attn(h, k, v, attn_mask=key_mask)  # key_mask (B, 1, 1, S) bool or None
        return x + self.mlp(self.ln2(x))  # (B, S, D)


class KVCache:
    """Preallocated self-attention keys/values of one decoder layer: k, v (B, nh, max_len, hs)."""

    def __init__(self, batch: int, n_heads: int, max_len: int, head_size: int, like: torch.Tensor):
        self.k = like.new_zeros(batch, n_heads, max_len, head_size)
        self.v = like.new_zeros(batch, n_heads, max_len, head_size)
        self.length = 0

    def append(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Write k, v (B, nh, T, hs) at the end; return all keys/values so far (B, nh, length, hs)."""
        T = k.shape[2]
        self.k[:, :, self.length:self.length + T] = k
        self.v[:, :, self.length:self.length + T] = v
        self.length += T
        return self.k[:, :, :self.length], self.v[:, :, :self.length]


class DecoderBlock(nn.Module):
    """Pre-LN causal self-attention (optionally cached), cross-attention to the encoder, MLP."""

    def __init__(self, s: BuiltinShape):
        super().__init__()
        self.ln1, self.ln2, self.ln3 = (nn.LayerNorm(s.d_model) for _ in range(3))
        self.self_attn = Attention(s.d_model, s.n_heads, s.dropout)
        self.cross_attn = Attention(s.d_model, s.n_heads, s.dropout)
        self.mlp = MLP(s.d_model, s.mlp_ratio, s.dropout)

    def forward(self, x: torch.Tensor, cross_kv: tuple[torch.Tensor, torch.Tensor], cross_mask: torch.Tensor,
                cache: KVCache | None = None) -> torch.Tensor:
        h = self.ln1(x)  # (B, T, D)
        k, v = self.self_attn.project_kv(h)  # (B, nh, T, hs)
        if cache is None:
            x = x + self.self_attn(h, k, v, is_causal=True)
        else:
            # Incremental step: the new query may see every cached position, so no mask is needed.
            if x.shape[1] != 1:
                raise ValueError("cached decoding takes one token per step")
            k, v = cache.append(k, v)  # (B, nh, t+1, hs)
            x = x + self.self_attn(h, k, v)
        x = x + self.cross_attn(self.ln2(x), *cross_kv, attn_mask=cross_mask)  # cross_mask (B, 1, 1, S)
        return x + self.mlp(self.ln3(x))  # (B, T, D)


# ----------------------------------------------------------------------------- the model


class BuiltinPolicy(Policy):
    """PaLI-style fused encoder-decoder planner with a value head on the decoder states."""

    backend = "builtin"

    def __init__(self, shape: BuiltinShape, grammar: PlanGrammar | None = None):
        super().__init__()
        s = self.shape = shape
        self.grammar = grammar  # masks tokens that cannot continue a plan, in sample() and forward() alike
        D = s.d_model
        self.patch_embed = nn.Conv2d(3, D, kernel_size=s.patch_px, stride=s.patch_px)
        self.image_pos = nn.Parameter(torch.zeros(1, s.num_image_tokens, D))
        self.vit = nn.ModuleList(EncoderBlock(s) for _ in range(s.vit_layers))
        self.vit_ln = nn.LayerNorm(D)
        self.tok_emb = nn.Embedding(s.vocab_size, D)
        self.prompt_pos = nn.Parameter(torch.zeros(1, s.max_prompt_tokens, D))
        self.encoder = nn.ModuleList(EncoderBlock(s) for _ in range(s.enc_layers))
        self.enc_ln = nn.LayerNorm(D)
        self.dec_pos = nn.Parameter(torch.zeros(1, s.max_output_tokens, D))
        self.decoder = nn.ModuleList(DecoderBlock(s) for _ in range(s.dec_layers))
        self.dec_ln = nn.LayerNorm(D)
        self.lm_head = nn.Linear(D, s.vocab_size, bias=False)
        # Untied from tok_emb: safetensors refuses shared tensors, and the table is small (V x D).
        self.value_head = nn.Sequential(nn.Linear(D, D), nn.Tanh(), nn.Linear(D, 1))
        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("proj.weight"):  # GPT-2: scale residual projections by depth
                nn.init.normal_(p, std=0.02 / math.sqrt(2 * (s.vit_layers + s.enc_layers + s.dec_layers)))
        for p in (self.image_pos, self.prompt_pos, self.dec_pos):
            nn.init.normal_(p, std=0.02)

    def init_value_head(self) -> None:
        """The model's own init (normal(0, 0.02), zero biases), so a fresh head starts near V = 0."""
        self.value_head.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    @classmethod
    def from_config(cls, cfg: Any, tokenizer: Any) -> "BuiltinPolicy":
        m = cfg.model
        traj = cfg.trajectory
        grammar = (PlanGrammar.from_tokenizer(tokenizer, traj.num_waypoints,
                                              max_step_m=max(traj.max_speed_mps, 0.0) / traj.output_hz)
                   if m.grammar_constrained else None)
        return cls(BuiltinShape(
            vocab_size=tokenizer.vocab_size, bos_id=tokenizer.bos_id, eos_id=tokenizer.eos_id,
            pad_id=tokenizer.pad_id, raster_px=cfg.raster.raster_px, d_model=m.d_model, n_heads=m.n_heads,
            enc_layers=m.enc_layers, dec_layers=m.dec_layers, vit_layers=m.vit_layers, patch_px=m.patch_px,
            mlp_ratio=m.mlp_ratio, dropout=m.dropout, max_prompt_tokens=m.max_prompt_tokens,
            max_output_tokens=m.max_output_tokens), grammar)

    @property
    def vocab_size(self) -> int:
        return self.shape.vocab_size

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ------------------------------------------------------------------ encoder

    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        """The vision part: images (B, H, W, 3) uint8 -> image tokens (B, N, D)."""
        s = self.shape
        H, W, C = images.shape[1:]
        if (H, W, C) != (s.raster_px, s.raster_px, 3):
            raise ValueError(f"images must be (B, {s.raster_px}, {s.raster_px}, 3), got {tuple(images.shape)}")
        x = images.to(self.image_pos.dtype).permute(0, 3, 1, 2) / 255.0  # (B, 3, H, W)
        p = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B, N, D)
        p = p + self.image_pos  # (B, N, D)
        for block in self.vit:
            p = block(p)  # (B, N, D)
        return self.vit_ln(p)

    def encode(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
               image_tokens: torch.Tensor | None = None) -> EncoderMemory:
        """`image_tokens`: encode_image(images), when the caller has it already (a frozen vision part)."""
        s = self.shape
        B = images.shape[0]
        prompt_ids, prompt_mask = prompt_ids[:, :s.max_prompt_tokens], prompt_mask[:, :s.max_prompt_tokens]
        p = self.encode_image(images) if image_tokens is None else image_tokens  # (B, N, D)
        P = prompt_ids.shape[1]
        t = self.tok_emb(prompt_ids) + self.prompt_pos[:, :P]  # (B, P, D)
        h = torch.cat([p, t], dim=1)  # (B, S, D)
        mask = torch.cat([prompt_mask.new_ones(B, p.shape[1]), prompt_mask.bool()], dim=1)  # (B, S)
        key_mask = mask[:, None, None, :]  # (B, 1, 1, S)
        for block in self.encoder:
            h = block(h, key_mask)  # (B, S, D)
        return EncoderMemory(states=self.enc_ln(h), mask=mask)

    # ------------------------------------------------------------------ decoder

    def _cross_kv(self, memory: EncoderMemory) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each decoder layer's cross-attention keys/values, computed once per batch."""
        return [block.cross_attn.project_kv(memory.states) for block in self.decoder]  # (B, nh, S, hs) x2

    def _decode(self, dec_in: torch.Tensor, memory: EncoderMemory, start: int = 0,
                caches: list[KVCache] | None = None,
                cross_kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
                rows: torch.Tensor | None = None) -> torch.Tensor:
        """dec_in (B, T) ids at positions start..start+T-1 -> final hidden states (B, T, D). `rows` (B,):
        decoder row i reads memory row rows[i] (memory holds the U distinct inputs)."""
        T = dec_in.shape[1]
        if start + T > self.shape.max_output_tokens:
            raise ValueError(f"decoder length {start + T} exceeds model.max_output_tokens={self.shape.max_output_tokens}")
        cross_kv = cross_kv if cross_kv is not None else self._cross_kv(memory)
        mask = memory.mask
        if rows is not None:  # keys/values projected once per distinct input, then spread over its rows
            cross_kv = [(k[rows], v[rows]) for k, v in cross_kv]  # (B, nh, S, hs) x2
            mask = mask[rows]
        cross_mask = mask[:, None, None, :]  # (B, 1, 1, S)
        x = self.tok_emb(dec_in) + self.dec_pos[:, start:start + T]  # (B, T, D)
        for i, block in enumerate(self.decoder):
            x = block(x, cross_kv[i], cross_mask, None if caches is None else caches[i])  # (B, T, D)
        return self.dec_ln(x)

    def frozen_parameters(self, part: str) -> list[nn.Parameter]:
        if part not in FROZEN_PARTS:
            raise ValueError(f"rl.freeze must be none, {' or '.join(FROZEN_PARTS)}, not {part!r}")
        return [p for name, p in self.named_parameters() if name.split(".")[0] in FROZEN_PARTS[part]]

    @torch.no_grad()
    def shared_pass(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
                    target_ids: torch.Tensor, freeze: str = "none") -> SharedPass:
        """The distinct inputs, the frozen part's output on them (vision: image tokens (U, N, D); encoder:
        the EncoderMemory (U rows)) and the grammar's mask along the targets."""
        rows, first = distinct_rows(images, prompt_ids, prompt_mask)
        frozen = None
        if freeze == "vision":
            frozen = self.encode_image(images[first])
        elif freeze == "encoder":
            frozen = self.encode(images[first], prompt_ids[first], prompt_mask[first])
        elif freeze != "none":
            self.frozen_parameters(freeze)  # refuses the unknown part
        allowed = self.grammar.sequence_mask(target_ids) if self.grammar is not None else None
        return SharedPass(rows=rows, first=first, frozen=frozen, allowed=allowed)

    def forward(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
                target_ids: torch.Tensor, constrained: bool = True, shared: SharedPass | None = None) -> ForwardOutput:
        """`shared`: shared_pass(...) of this batch, from this model or one with the same frozen part."""
        rows = allowed = None
        if shared is None:
            memory = self.encode(images, prompt_ids, prompt_mask)
        else:
            rows, first, allowed = shared.rows, shared.first, shared.allowed
            memory = shared.frozen if isinstance(shared.frozen, EncoderMemory) else self.encode(
                images[first], prompt_ids[first], prompt_mask[first], image_tokens=shared.frozen)  # U rows
        bos = target_ids.new_full((target_ids.shape[0], 1), self.shape.bos_id)  # (B, 1)
        dec_in = torch.cat([bos, target_ids[:, :-1]], dim=1)  # (B, L)
        hidden = self._decode(dec_in, memory, rows=rows)  # (B, L, D)
        logits = self.lm_head(hidden)  # (B, L, V)
        if self.grammar is not None and constrained:
            logits = self.grammar.constrain_sequence(logits, target_ids, allowed)
        values = self.value_head(hidden).squeeze(-1)  # (B, L)
        return ForwardOutput(logits=logits, values=values, hidden=hidden)

    @torch.no_grad()
    def sample(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
               max_new_tokens: int, temperature: float = 1.0, greedy: bool = False,
               generator: torch.Generator | None = None, use_cache: bool = True,
               median: bool = False, samples: int = 1) -> SampleOutput:
        """Decode plans: sampled at `temperature`, or greedy; with `median` (greedy, with the grammar),
        each number is picked by the weighted median of its values instead of its mode (median_token).
        `samples` plans per input row, from one encoding of it (Policy.sample)."""
        s = self.shape
        median = median and greedy and self.grammar is not None
        if not 1 <= max_new_tokens <= s.max_output_tokens:
            raise ValueError(f"max_new_tokens must be in [1, {s.max_output_tokens}], got {max_new_tokens}")
        K = check_samples(samples)
        memory = self.encode(images, prompt_ids, prompt_mask)  # once per distinct input
        cross_kv = self._cross_kv(memory) if use_cache else None  # (U, nh, S, hs) x2 per layer
        if K > 1:  # spread over the K plans of each input: row b * K + j reads input b
            cross_kv = None if cross_kv is None else [(k.repeat_interleave(K, 0), v.repeat_interleave(K, 0))
                                                      for k, v in cross_kv]  # (B, nh, S, hs) x2
            memory = EncoderMemory(states=memory.states.repeat_interleave(K, 0), mask=memory.mask.repeat_interleave(K, 0))
        B = images.shape[0] * K
        dec_in = torch.full((B, 1), s.bos_id, dtype=torch.long, device=images.device)  # (B, 1)
        done = torch.zeros(B, dtype=torch.bool, device=images.device)  # (B,)
        tokens: list[torch.Tensor] = []
        logprobs: list[torch.Tensor] = []
        state = self.grammar.initial(B, images.device) if self.grammar is not None else None
        if use_cache:
            hs = s.d_model // s.n_heads
            caches = [KVCache(B, s.n_heads, max_new_tokens, hs, memory.states) for _ in self.decoder]
        for t in range(max_new_tokens):
            if use_cache:
                h = self._decode(dec_in[:, -1:], memory, start=t, caches=caches, cross_kv=cross_kv)  # (B, 1, D)
            else:
                h = self._decode(dec_in, memory)  # (B, t+1, D): full recompute, encoder memory reused
            logits = self.lm_head(h[:, -1])  # (B, V)
            if median:
                logits, allowed, values = self.grammar.constrain_with_values(logits, state)
                logp = torch.log_softmax(logits.float(), dim=-1)  # (B, V)
                token = median_token(logp, values)
                logprob = logp.gather(-1, token[:, None]).squeeze(-1)
            else:
                if state is not None:
                    logits, allowed = self.grammar.constrain(logits, state)
                token, logprob = pick_token(logits, temperature, greedy, generator)  # (B,), (B,)
            token = token.masked_fill(done, s.pad_id)
            if state is not None:
                state = self.grammar.advance(state, token, allowed)
            tokens.append(token)
            logprobs.append(logprob)
            done = done | (token == s.eos_id)
            if bool(done.all()):
                break
            dec_in = torch.cat([dec_in, token[:, None]], dim=1)  # (B, t+2)
        return finish_sample(tokens, logprobs, s.eos_id, s.pad_id)
