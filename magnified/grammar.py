"""Grammar-constrained decoding of plans: mask every token that cannot continue "x, y and x, y ...".

The plan language is the canonical one that `trajectory_text.encode_plan` writes: exactly
`num_waypoints` waypoints `x, y`, each number `-?[0-9]{1,3}.[0-9]{decimals}`, joined by " and ",
then EOS. A character automaton for one waypoint and its separator is run over every token's text
once, at construction, which gives a table next_state[state, token]; a counter of separators
consumed so far makes the automaton exact (EOS only after the last waypoint, no " and" after it).

The same mask is applied when sampling (step by step) and in the teacher-forced pass (the states
along the given target), so the log-prob a sampler returns equals the teacher-forced one, and the
KL to a reference with the same grammar is taken over the same support. A target that leaves the
language (a hand-written plan with a 4-digit number, say) switches the constraint off for that row
from the token that leaves it on, instead of giving that token a log-prob of about -1e9 (an SFT loss
that large would wreck training). A sampler with the same grammar never writes such a token.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

# A masked logit: exp underflows to exactly 0 in float32 and bfloat16, yet differences of two masked
# log-probs stay finite (no 0 * inf = nan in a full-vocabulary KL).
MASKED_LOGIT = -1e9
MAX_INT_DIGITS = 3  # |x|, |y| < 1000 m: 8 s at 60 m/s is 480 m


class _Automaton:
    """The character automaton of one waypoint "x, y" followed by " and " (back to the start)."""

    def __init__(self, decimals: int) -> None:
        if decimals < 1:
            raise ValueError(f"grammar: decimals must be >= 1, got {decimals}")
        self.names: list[str] = []
        self.edges: dict[int, dict[str, int]] = {}

        def state(name: str) -> int:
            self.names.append(name)
            return len(self.names) - 1

        def number(prefix: str, start: int) -> int:
            """States of one number after `start`; returns its last (complete) state."""
            neg = state(f"{prefix}-")
            ints = [state(f"{prefix}int{k}") for k in range(1, MAX_INT_DIGITS + 1)]
            dot = state(f"{prefix}.")
            fracs = [state(f"{prefix}frac{k}") for k in range(1, decimals + 1)]
            digits = "0123456789"
            self.edges[start] = {"-": neg, **{d: ints[0] for d in digits}}
            self.edges[neg] = {d: ints[0] for d in digits}
            for k, s in enumerate(ints):
                self.edges[s] = {".": dot, **({d: ints[k + 1] for d in digits} if k + 1 < len(ints) else {})}
            self.edges[dot] = {d: fracs[0] for d in digits}
            for k, s in enumerate(fracs[:-1]):
                self.edges[s] = {d: fracs[k + 1] for d in digits}
            return fracs[-1]

        self.start = state("x")
        x_done = number("x", self.start)
        comma = state(",")
        y_start = state(", ")
        self.edges[x_done] = {",": comma}
        self.edges[comma] = {" ": y_start}
        self.waypoint_done = number("y", y_start)
        sep = [state(name) for name in (" ", " a", " an", " and")]
        self.edges[self.waypoint_done] = {" ": sep[0]}
        self.edges[sep[0]] = {"a": sep[1]}
        self.edges[sep[1]] = {"n": sep[2]}
        self.edges[sep[2]] = {"d": sep[3]}
        self.edges[sep[3]] = {" ": self.start}  # one separator more
        self.separator = set(sep)
        self.dead = state("dead")  # off the language: unconstrained from here on
        self.finished = state("finished")  # after EOS: padding, unconstrained

    @property
    def num_states(self) -> int:
        return len(self.names)

    def run(self, s: int, text: str) -> tuple[int, int, bool]:
        """(state after text, separators completed, whether it passed through a separator state)."""
        completed, entered = 0, False
        for c in text:
            nxt = self.edges.get(s, {}).get(c)
            if nxt is None:
                return self.dead, completed, entered
            if nxt in self.separator:
                entered = True
            if s in self.separator and nxt == self.start:
                completed += 1
            s = nxt
        return s, completed, entered


class PlanGrammar:
    """Token masks for plans of `num_waypoints` waypoints, built from a tokenizer's token texts.

    State of a row: (automaton state (B,) int64, separators consumed (B,) int64).
    """

    def __init__(self, token_texts: list[str | None], eos_id: int, num_waypoints: int, decimals: int = 2) -> None:
        if num_waypoints < 1:
            raise ValueError(f"grammar: num_waypoints must be >= 1, got {num_waypoints}")
        a = self.automaton = _Automaton(decimals)
        self.eos_id, self.num_waypoints = eos_id, num_waypoints
        S, V = a.num_states, len(token_texts)
        nxt = np.full((S, V), a.dead, dtype=np.int64)
        inc = np.zeros((S, V), dtype=np.int64)
        enters_sep = np.zeros((S, V), dtype=bool)
        for s in range(S):
            if s in (a.dead, a.finished):
                nxt[s] = s
                continue
            for t, text in enumerate(token_texts):
                if text:  # special tokens (None or "") never continue a plan
                    nxt[s, t], inc[s, t], enters_sep[s, t] = a.run(s, text)
        allowed = nxt != a.dead
        allowed[a.dead] = allowed[a.finished] = True
        allowed[:, eos_id] = False  # EOS is decided with the counter, in mask()
        nxt[:, eos_id] = a.finished
        self._tables = {"next": torch.from_numpy(nxt), "inc": torch.from_numpy(inc),
                        "enters_sep": torch.from_numpy(enters_sep), "allowed": torch.from_numpy(allowed)}
        self._device_tables: dict[torch.device, dict[str, torch.Tensor]] = {}

    @classmethod
    def from_tokenizer(cls, tokenizer: Any, num_waypoints: int, decimals: int = 2) -> "PlanGrammar":
        special = {tokenizer.pad_id, tokenizer.bos_id, tokenizer.eos_id, getattr(tokenizer, "unk_id", -1)}
        texts = [None if i in special else tokenizer.decode([i]) for i in range(tokenizer.vocab_size)]
        return cls(texts, tokenizer.eos_id, num_waypoints, decimals)

    def _t(self, device: torch.device) -> dict[str, torch.Tensor]:
        if device not in self._device_tables:
            self._device_tables[device] = {k: v.to(device) for k, v in self._tables.items()}
        return self._device_tables[device]

    def initial(self, batch: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """The state before the first output token."""
        start = torch.full((batch,), self.automaton.start, dtype=torch.int64, device=device)
        return start, torch.zeros(batch, dtype=torch.int64, device=device)

    def mask(self, state: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """(B, V) bool: the tokens that keep each row in the language."""
        s, seps = state
        t, a = self._t(s.device), self.automaton
        last = seps >= self.num_waypoints - 1  # (B,) no separator may follow
        allowed = t["allowed"][s] & ~(t["enters_sep"][s] & last[:, None])  # (B, V)
        free = (s == a.dead) | (s == a.finished)
        allowed[:, self.eos_id] = free | ((s == a.waypoint_done) & last)
        return allowed

    def advance(self, state: tuple[torch.Tensor, torch.Tensor], tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The state after each row's token (B,) int64; a token outside the mask leads off the language."""
        s, seps = state
        t, a = self._t(s.device), self.automaton
        outside = ~self.mask(state).gather(1, tokens[:, None]).squeeze(1)  # (B,)
        new_s = t["next"][s, tokens]
        new_s = torch.where(outside & (new_s != a.finished), torch.full_like(new_s, a.dead), new_s)
        return new_s, seps + t["inc"][s, tokens]

    def constrain(self, logits: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """logits (B, V) of one decoding step -> masked logits."""
        return logits.masked_fill(~self.mask(state), MASKED_LOGIT)

    def constrain_sequence(self, logits: torch.Tensor, target_ids: torch.Tensor) -> torch.Tensor:
        """Teacher-forced logits (B, L, V), position j predicting target_ids[:, j] -> masked logits."""
        B, L = target_ids.shape
        state = self.initial(B, target_ids.device)
        masks = []
        for j in range(L):
            m = self.mask(state)  # (B, V)
            outside = ~m.gather(1, target_ids[:, j, None])  # (B, 1): this token leaves the language
            masks.append(m | outside)
            state = self.advance(state, target_ids[:, j])
        return logits.masked_fill(~torch.stack(masks, dim=1), MASKED_LOGIT)
