"""The backend-independent policy interface: encode, sample, teacher-forced forward, value head."""
from __future__ import annotations

import abc
import os
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from magnified.inputs.codec import Alignment, DecodeResult
from magnified.types.scene import Scene


@dataclass(frozen=True)
class SampleOutput:
    """A batch of sampled plans. B rows, L = steps taken (<= max_new_tokens).

    tokens   (B, L) int64, sampled ids without BOS; pad_id after a row's EOS
    logprobs (B, L) float32, log-prob of each token under the distribution it was drawn from
             (logits / temperature; greedy: temperature 1); 0 where mask is False
    mask     (B, L) bool, True up to and including the row's EOS
    """

    tokens: torch.Tensor
    logprobs: torch.Tensor
    mask: torch.Tensor

    def validate(self) -> None:
        if not (self.tokens.shape == self.logprobs.shape == self.mask.shape and self.tokens.dim() == 2):
            raise ValueError(f"SampleOutput shapes differ: {self.tokens.shape}, {self.logprobs.shape}, {self.mask.shape}")
        if self.tokens.dtype != torch.int64 or self.mask.dtype != torch.bool:
            raise ValueError(f"SampleOutput dtypes must be int64/bool, got {self.tokens.dtype}/{self.mask.dtype}")

    @property
    def lengths(self) -> torch.Tensor:
        """(B,) int64, tokens per row including EOS."""
        return self.mask.sum(dim=1)


@dataclass(frozen=True)
class ForwardOutput:
    """Teacher-forced outputs over target positions j = 0..L-1.

    logits (B, L, V) float, position j predicts target_ids[:, j] (full vocabulary)
    values (B, L)    float, V(s_j) from the same decoder hidden state
    hidden (B, L, D) float, the decoder's final hidden states
    """

    logits: torch.Tensor
    values: torch.Tensor
    hidden: torch.Tensor

    def logprobs_of(self, target_ids: torch.Tensor) -> torch.Tensor:
        """(B, L) log pi(target_ids[:, j] | s_j) at temperature 1."""
        logp = torch.log_softmax(self.logits.float(), dim=-1)  # (B, L, V)
        return logp.gather(-1, target_ids.unsqueeze(-1)).squeeze(-1)  # (B, L)


@dataclass(frozen=True)
class SharedPass:
    """What a policy and its frozen reference compute once per RL batch (rl.freeze), without gradients.

    rows (B,) int64: each row's index among the U distinct (image, prompt) inputs; first (U,) int64: the
    first row of each (the plans sampled for one scene share their inputs, so the encoder runs U times)
    frozen: the frozen part's output for the U inputs (backend-specific), None when nothing is frozen
    allowed (B, L, V) bool: the decoding constraint along the targets, None without one
    """

    rows: torch.Tensor
    first: torch.Tensor
    frozen: Any = None
    allowed: torch.Tensor | None = None


def distinct_rows(*tensors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(rows (B,), first (U,)) int64 of the distinct rows of tensors sharing dim 0: row i equals row first[rows[i]]."""
    seen: dict[bytes, int] = {}
    rows, first = [], []
    host = [t.detach().cpu().contiguous().numpy() for t in tensors]
    for i in range(tensors[0].shape[0]):
        key = b"".join(h[i].tobytes() for h in host)
        if key not in seen:
            seen[key] = len(first)
            first.append(i)
        rows.append(seen[key])
    dev = tensors[0].device
    return torch.tensor(rows, dtype=torch.int64, device=dev), torch.tensor(first, dtype=torch.int64, device=dev)


class Policy(nn.Module, abc.ABC):
    """A vision-language planner: (raster, prompt tokens) -> plan tokens, with a value head.

    images      (B, H, W, 3) uint8 rasters (converted to float / 255 inside the model)
    prompt_ids  (B, P) int64, right-padded; prompt_mask (B, P) bool, True on real tokens
    target_ids  (B, L) int64 plan tokens ending with EOS (no BOS)
    """

    backend: str = ""

    @property
    @abc.abstractmethod
    def vocab_size(self) -> int:
        """Size of the output distribution V."""

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    @abc.abstractmethod
    def encode(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor) -> Any:
        """Run the vision and prompt encoder once; the result feeds `sample`/`forward`."""

    @abc.abstractmethod
    def sample(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
               max_new_tokens: int, temperature: float = 1.0, greedy: bool = False,
               generator: torch.Generator | None = None, use_cache: bool = True,
               median: bool = False, samples: int = 1) -> SampleOutput:
        """Batched decoding until every row has written EOS or max_new_tokens are reached; `median`
        (with greedy) asks for median decoding of numbers where the backend supports it.

        `samples` = K: each input row b gives K output rows, b * K .. b * K + K - 1, decoded from one
        encoding of its prefix (image and prompt): the encoder output and the prefix's keys/values are
        expanded, not recomputed."""

    @abc.abstractmethod
    def forward(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
                target_ids: torch.Tensor, constrained: bool = True) -> ForwardOutput:
        """Teacher-forced pass: decoder input is BOS + target_ids[:, :-1].

        constrained: apply the backend's decoding constraint (the built-in plan grammar) to the
        logits, as `sample` does, so log-probs and KL match what was sampled (RL). SFT trains on
        the unconstrained logits (plain cross-entropy; the constraint is a decoding-time choice).
        A backend without a constraint ignores it.
        """

    def frozen_parameters(self, part: str) -> list[nn.Parameter]:
        """The parameters rl.freeze = `part` keeps fixed; a backend without such a part refuses."""
        raise ValueError(f"rl.freeze = {part!r}: the {self.backend} backend has no frozen part; use none")

    def shared_pass(self, images: torch.Tensor, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor,
                    target_ids: torch.Tensor, freeze: str = "none") -> SharedPass | None:
        """What `forward(..., shared=...)` of this model and of a copy with the same frozen part can reuse;
        None: nothing (each forward computes everything)."""
        if freeze != "none":
            self.frozen_parameters(freeze)
        return None

    def init_value_head(self) -> None:
        """Re-initialise the value head (RLFT starts with a fresh baseline); backends use their own init."""
        for m in self.value_head.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()

    def extra_files(self) -> dict[str, bytes]:
        """Backend files a checkpoint must hold besides model.safetensors (e.g. an HF config)."""
        return {}


def sft_loss(logits: torch.Tensor, target_ids: torch.Tensor, target_mask: torch.Tensor) -> torch.Tensor:
    """Teacher-forced cross-entropy: mean over the valid target tokens of the batch.

    logits (B, L, V), target_ids (B, L) int64, target_mask (B, L) bool (padding after EOS is False).
    """
    nll = torch.nn.functional.cross_entropy(logits.float().transpose(1, 2), target_ids, reduction="none")  # (B, L)
    mask = target_mask.to(nll.dtype)
    return (nll * mask).sum() / mask.sum().clamp(min=1.0)


# ----------------------------------------------------------------------------- sampling helpers


def pick_token(logits: torch.Tensor, temperature: float, greedy: bool,
               generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One decoding step. logits (B, V) -> (token (B,) int64, logprob (B,) float32).

    The log-prob is that of the distribution the token was drawn from: softmax(logits / T),
    or softmax(logits) when greedy, so it matches a teacher-forced pass at the same T.
    """
    if not greedy and temperature <= 0:
        raise ValueError(f"temperature must be > 0 when sampling, got {temperature}")
    scaled = logits.float() if greedy else logits.float() / temperature  # (B, V)
    logp = torch.log_softmax(scaled, dim=-1)  # (B, V)
    if greedy:
        token = logp.argmax(dim=-1)  # (B,)
    else:
        token = torch.multinomial(logp.exp(), 1, generator=generator).squeeze(-1)  # (B,)
    return token, logp.gather(-1, token.unsqueeze(-1)).squeeze(-1)


def median_token(logp: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Median decoding of numbers: logp (B, V) log-probs, values (B, V) the signed number each token
    leads to (NaN: none; PlanGrammar.integer_values) -> token (B,) int64.

    Where at least half the mass is on tokens with a value, the token is the most likely one among
    those of the weighted-median value; elsewhere the argmax. The argmax of an integer part split
    between two values, then of a fraction spread thin over 100 tokens, drifts a plan away from the
    bulk of what the model would sample (greedy plans crawl); the median stays in it.
    """
    p = logp.exp()  # (B, V)
    valued = ~torch.isnan(values) & (p > 0)
    mass = (p * valued).sum(-1)  # (B,)
    key = torch.where(valued, values, torch.full_like(values, float("inf")))
    order = key.argsort(dim=-1)  # (B, V) ascending value, unvalued last
    cum = torch.cumsum((p * valued).gather(-1, order), dim=-1)  # (B, V)
    first = (cum < 0.5 * mass[:, None]).sum(-1).clamp(max=values.shape[-1] - 1)  # (B,)
    median = key.gather(-1, order.gather(-1, first[:, None]))  # (B, 1)
    at_median = valued & (key == median)
    token = torch.where(at_median, logp, torch.full_like(logp, float("-inf"))).argmax(-1)
    return torch.where(mass >= 0.5, token, logp.argmax(-1))


def check_samples(samples: int) -> int:
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    return samples


def finish_sample(tokens: list[torch.Tensor], logprobs: list[torch.Tensor], eos_id: int,
                  pad_id: int) -> SampleOutput:
    """Stack per-step tokens/log-probs (each (B,)) and mask everything after each row's EOS."""
    tok = torch.stack(tokens, dim=1)  # (B, L)
    lp = torch.stack(logprobs, dim=1).float()  # (B, L)
    is_eos = (tok == eos_id).long()  # (B, L)
    eos_before = torch.cumsum(is_eos, dim=1) - is_eos  # (B, L) EOS strictly before j
    mask = eos_before == 0  # (B, L) True up to and including the first EOS
    out = SampleOutput(tokens=tok.masked_fill(~mask, pad_id), logprobs=lp.masked_fill(~mask, 0.0), mask=mask)
    out.validate()
    return out


def configure_threads(num_workers: int, threads: int = 0) -> int:
    """sft.threads > 0: that many on any machine (the weights depend on it); 0: OMP_NUM_THREADS, else a core left
    per data worker (oversubscribed OpenMP threads spin and slow a CPU step several-fold)."""
    if threads > 0:
        torch.set_num_threads(threads)
    elif "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) - num_workers))
    return torch.get_num_threads()


def pick_device() -> torch.device:
    """CUDA where present, else CPU."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


# ----------------------------------------------------------------------------- planners


@dataclass(frozen=True)
class PlanResult:
    """One plan for one scene, from any planner: the model, or a baseline that writes no text.

    xy          (N, 2) float64 [m] in the scene's ego frame at its current time, waypoint k at (k+1)/hz s;
                a model's parsed waypoints are padded to N by holding the last parsed point (the origin if none)
    hz          [Hz] rate of xy
    num_parsed  waypoints the codec could parse (all N for a baseline); parse_ok: the text was a complete plan
    The model's text and its tokens, None or empty for baselines:
    decoded, alignment  the codec's parse and each waypoint's token span
    tokens      (L,) int64 output tokens up to and including EOS; logprobs (L,) float32 sampling log-probs
    offsets     (L, 2) int character [start, end) of each output token in `text` (EOS: empty at the end)
    raster      (H, W, 3) uint8 and prompt_ids (P,) int64: the model inputs, kept for the rollout
    """

    xy: np.ndarray
    hz: float
    num_parsed: int
    parse_ok: bool
    decoded: DecodeResult | None = None
    alignment: Alignment | None = None
    text: str = ""
    tokens: np.ndarray | None = None
    logprobs: np.ndarray | None = None
    offsets: np.ndarray | None = None
    raster: np.ndarray | None = None
    prompt_ids: np.ndarray | None = None


class Planner(Protocol):
    """What the re-plan loop drives: a batch of scenes in, one PlanResult per scene out.

    uses_log: the planner is privileged (the log replay): the loop hands it the log at the current step
    instead of the observation of the simulated past. `generator` seeds sampling planners; others ignore it.
    """

    uses_log: bool

    def plan(self, scenes: list[Scene], generator: torch.Generator | None = None) -> list[PlanResult]: ...
