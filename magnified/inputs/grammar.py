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

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from magnified.inputs.tokenizer import special_ids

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

    def numeric(self, s: int, text: str) -> tuple[int, bool, bool, int, int, bool]:
        """What text, read from state s, does to an integer part: (coord 0 = x, 1 = y, -1 = none,
        starts a new number, that number is negative, digits appended as a value, how many, ends the
        integer part with its "."). Only the last number the text touches counts (the built-in
        vocabulary has no piece that spans two)."""
        coord, starts, neg, val, n, ends = -1, False, False, 0, 0, False
        for c in text:
            nxt = self.edges.get(s, {}).get(c)
            if nxt is None:
                break
            name = self.names[nxt]
            if name[0] in "xy" and name[1:] in ("-", "int1", "int2", "int3", "."):
                k = "xy".index(name[0])
                if name[1:] == "-" or (name[1:] == "int1" and self.names[s][1:] != "-"):
                    coord, starts, neg, val, n, ends = k, True, name[1:] == "-", 0, 0, False
                if name[1:].startswith("int"):
                    coord, val, n = k, val * 10 + int(c), n + 1
                elif name[1:] == ".":
                    coord, ends = k, True
            s = nxt
        return coord, starts, neg, val, n, ends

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


@dataclass(frozen=True)
class GrammarState:
    """Where each of B rows is: automaton state s and separators consumed seps (B,) int64; the
    integer part being written: magnitude val (B,) float32, neg (B,) bool, digits (B,) int64; the
    current waypoint's x integer part (B,) and the previous waypoint's (x, y) integer parts prev (B, 2)."""

    s: torch.Tensor
    seps: torch.Tensor
    val: torch.Tensor
    neg: torch.Tensor
    digits: torch.Tensor
    x: torch.Tensor
    prev: torch.Tensor


class PlanGrammar:
    """Token masks for plans of `num_waypoints` waypoints, built from a tokenizer's token texts.

    With max_step_m > 0 the mask also keeps each waypoint near the one before it (the first: near
    the ego at the origin): an integer part that can no longer end within max_step_m (+1 m for the
    fraction) of the previous waypoint's, coordinate by coordinate, is masked. That is the check of
    `trajectory_text.check_plausible` moved into decoding, where it costs no rollout: "149.01 and
    15.09" (a digit dropped) cannot be written, the "9" after "15" is then the only way on.
    """

    def __init__(self, token_texts: list[str | None], eos_id: int, num_waypoints: int, decimals: int = 2,
                 max_step_m: float = 0.0) -> None:
        if num_waypoints < 1:
            raise ValueError(f"grammar: num_waypoints must be >= 1, got {num_waypoints}")
        a = self.automaton = _Automaton(decimals)
        self.eos_id, self.num_waypoints, self.max_step_m = eos_id, num_waypoints, float(max_step_m)
        S, V = a.num_states, len(token_texts)
        nxt = np.full((S, V), a.dead, dtype=np.int64)
        inc = np.zeros((S, V), dtype=np.int64)
        enters_sep = np.zeros((S, V), dtype=bool)
        coord = np.full((S, V), -1, dtype=np.int64)
        starts, neg, ends = (np.zeros((S, V), dtype=bool) for _ in range(3))
        app_val, app_len = np.zeros((S, V), dtype=np.float32), np.zeros((S, V), dtype=np.int64)
        for s in range(S):
            if s in (a.dead, a.finished):
                nxt[s] = s
                continue
            for t, text in enumerate(token_texts):
                if text:  # special tokens (None or "") never continue a plan
                    nxt[s, t], inc[s, t], enters_sep[s, t] = a.run(s, text)
                    coord[s, t], starts[s, t], neg[s, t], app_val[s, t], app_len[s, t], ends[s, t] = a.numeric(s, text)
        # The fraction a token writes after the ".", as the middle of what it can still become:
        # ".2" (then one more digit) is 0.245, "." alone 0.495, ".25" itself; 0.5 where none is written yet.
        frac = np.full(V, 0.5, dtype=np.float32)
        step = 10.0 ** -decimals
        for t, text in enumerate(token_texts):
            if text and "." in text:
                digits_after = "".join(itertools.takewhile(str.isdigit, text.split(".", 1)[1]))[:decimals]
                k = len(digits_after)
                lo = int(digits_after) / 10 ** k if k else 0.0
                frac[t] = lo + (10.0 ** -k - step) / 2 if k < decimals else lo
        numeric = {"frac": frac, "coord": coord, "starts": starts, "neg": neg, "ends": ends, "app_val": app_val,
                   "app_pow": (10.0 ** app_len).astype(np.float32), "app_len": app_len}
        allowed = nxt != a.dead
        allowed[a.dead] = allowed[a.finished] = True
        allowed[:, eos_id] = False  # EOS is decided with the counter, in mask()
        nxt[:, eos_id] = a.finished
        self._tables = {"next": torch.from_numpy(nxt), "inc": torch.from_numpy(inc),
                        "enters_sep": torch.from_numpy(enters_sep), "allowed": torch.from_numpy(allowed),
                        **{k: torch.from_numpy(v) for k, v in numeric.items()}}
        self._device_tables: dict[torch.device, dict[str, torch.Tensor]] = {}

    @classmethod
    def from_tokenizer(cls, tokenizer: Any, num_waypoints: int, decimals: int = 2,
                       max_step_m: float = 0.0) -> "PlanGrammar":
        special = special_ids(tokenizer)
        texts = [None if i in special else tokenizer.decode([i]) for i in range(tokenizer.vocab_size)]
        return cls(texts, tokenizer.eos_id, num_waypoints, decimals, max_step_m)

    def _t(self, device: torch.device) -> dict[str, torch.Tensor]:
        if device not in self._device_tables:
            self._device_tables[device] = {k: v.to(device) for k, v in self._tables.items()}
        return self._device_tables[device]

    def initial(self, batch: int, device: torch.device) -> GrammarState:
        """The state before the first output token: the ego at the origin."""
        z = torch.zeros(batch, dtype=torch.float32, device=device)  # integers < 1000: exact
        return GrammarState(s=torch.full((batch,), self.automaton.start, dtype=torch.int64, device=device),
                            seps=torch.zeros(batch, dtype=torch.int64, device=device), val=z.clone(),
                            neg=torch.zeros(batch, dtype=torch.bool, device=device),
                            digits=torch.zeros(batch, dtype=torch.int64, device=device), x=z.clone(),
                            prev=torch.zeros(batch, 2, dtype=torch.float32, device=device))

    def _number_after(self, state: GrammarState, t: dict[str, torch.Tensor], tokens: torch.Tensor | None = None):
        """(coord, ends, magnitude, negative, digits) of the integer part each token leaves: for every
        token of the vocabulary (B, V), or for each row's `tokens` (B,) only."""
        if tokens is None:
            at = (state.s,)  # table rows (B, V)
            val, neg, digits = state.val[:, None], state.neg[:, None], state.digits[:, None]
        else:
            at = (state.s, tokens)  # table entries (B,)
            val, neg, digits = state.val, state.neg, state.digits
        starts = t["starts"][at]
        app_val, app_len = t["app_val"][at], t["app_len"][at]
        val = torch.where(starts, app_val, val * t["app_pow"][at] + app_val)
        neg = torch.where(starts, t["neg"][at], neg)
        digits = torch.where(starts, app_len, digits + app_len)
        return t["coord"][at], t["ends"][at], val, neg, digits

    def _reachable(self, state: GrammarState, t: dict[str, torch.Tensor], reach: float):
        """Where the integer part each token leaves can end within `reach` of the previous waypoint's
        (per coordinate), with the fewest more digits that allow it: (coord (B, V), found (B, V) bool,
        lo, hi (B, V) the signed integers it can then become, neg (B, V))."""
        coord, ends, val, neg, digits = self._number_after(state, t)
        prev = state.prev.gather(1, coord.clamp(min=0))  # (B, V)
        lo = torch.full_like(val, float("inf"))
        hi = torch.full_like(val, float("-inf"))
        for extra in range(MAX_INT_DIGITS + 1):  # the number ends after `extra` more digits
            scale = 10.0 ** extra
            can = (digits + extra <= MAX_INT_DIGITS) & ((digits + extra) >= 1) & (~ends | (extra == 0))
            m_lo, m_hi = val * scale, val * scale + scale - 1  # magnitudes reachable
            s_lo = torch.maximum(torch.where(neg, -m_hi, m_lo), prev - reach)
            s_hi = torch.minimum(torch.where(neg, -m_lo, m_hi), prev + reach)
            first = can & (s_lo <= s_hi) & torch.isinf(lo)
            lo, hi = torch.where(first, s_lo, lo), torch.where(first, s_hi, hi)
        return coord, torch.isfinite(lo), lo, hi, neg

    def _values(self, state: GrammarState, t: dict[str, torch.Tensor], reached) -> torch.Tensor:
        """integer_values from _reachable's output."""
        coord, found, lo, hi, neg = reached
        frac = t["frac"][None, :]  # (1, V) the fraction written by a "." token, or 0.5 still to come
        mid = (lo + hi) / 2 + torch.where(neg, -frac, frac)
        return torch.where((coord >= 0) & found, mid, torch.full_like(mid, float("nan")))

    @property
    def _value_reach(self) -> float:
        """How far from the previous waypoint a number is read (the step limit, or 999 m without one)."""
        return (self.max_step_m if self.max_step_m > 0 else 999.0) + 1.0

    def integer_values(self, state: GrammarState) -> torch.Tensor:
        """(B, V) float: the signed number each token leads to, NaN where the token touches no
        integer part. An integer part that may still grow is read with the fewest more digits that keep
        it within max_step_m (+1 m) of the previous waypoint (without a step limit: within 999 m), as
        the tokenizer writes numbers: "14" is 14 after the ego, 140-149 (their middle) after x = 140.
        A fraction not written yet counts as 0.5, ".2" as 0.245: "14" is 14.5, "14" then ".25" 14.25."""
        t = self._t(state.s.device)
        return self._values(state, t, self._reachable(state, t, self._value_reach))

    def mask(self, state: GrammarState, reached=None) -> torch.Tensor:
        """(B, V) bool: the tokens that keep each row in the language. `reached`: _reachable at
        max_step_m + 1, when the caller has it already."""
        s, seps = state.s, state.seps
        t, a = self._t(s.device), self.automaton
        last = seps >= self.num_waypoints - 1  # (B,) no separator may follow
        allowed = t["allowed"][s] & ~(t["enters_sep"][s] & last[:, None])  # (B, V)
        if self.max_step_m > 0:
            coord, found, _, _, _ = self._reachable(state, t, self.max_step_m + 1.0) if reached is None else reached
            near = allowed & (found | (coord < 0))  # the integer part can still end within the step limit
            allowed = torch.where(near.any(dim=1, keepdim=True), near, allowed)  # never an empty row
        free = (s == a.dead) | (s == a.finished)
        allowed[:, self.eos_id] = free | ((s == a.waypoint_done) & last)
        return allowed

    def advance(self, state: GrammarState, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> GrammarState:
        """The state after each row's token (B,) int64; a token outside the mask (mask(state), when
        not given) leads off the language."""
        s, seps = state.s, state.seps
        t, a = self._t(s.device), self.automaton
        mask = self.mask(state) if mask is None else mask
        outside = ~mask.gather(1, tokens[:, None]).squeeze(1)  # (B,)
        new_s = t["next"][s, tokens]
        new_s = torch.where(outside & (new_s != a.finished), torch.full_like(new_s, a.dead), new_s)
        coord, ends, val, neg, digits = self._number_after(state, t, tokens)  # (B,) each
        touched = coord >= 0
        signed = torch.where(neg, -val, val)
        x = torch.where(touched & ends & (coord == 0), signed, state.x)
        y_done = touched & ends & (coord == 1)
        prev = torch.where(y_done[:, None], torch.stack([x, signed], dim=1), state.prev)
        return GrammarState(s=new_s, seps=seps + t["inc"][s, tokens], val=torch.where(touched, val, state.val),
                            neg=torch.where(touched, neg, state.neg),
                            digits=torch.where(touched, digits, state.digits), x=x, prev=prev)

    def constrain(self, logits: torch.Tensor, state: GrammarState) -> tuple[torch.Tensor, torch.Tensor]:
        """logits (B, V) of one decoding step -> (masked logits, the mask (B, V) bool for advance)."""
        mask = self.mask(state)
        return logits.masked_fill(~mask, MASKED_LOGIT), mask

    def constrain_with_values(self, logits: torch.Tensor, state: GrammarState
                              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """constrain, plus integer_values (B, V) for median decoding, from one pass over the numbers."""
        t = self._t(state.s.device)
        reached = self._reachable(state, t, self._value_reach)
        mask = self.mask(state, reached if self.max_step_m > 0 else None)  # the same reach when limited
        return logits.masked_fill(~mask, MASKED_LOGIT), mask, self._values(state, t, reached)

    def sequence_mask(self, target_ids: torch.Tensor) -> torch.Tensor:
        """(B, L, V) bool: the tokens allowed at each teacher-forced position j (predicting target_ids[:, j]).
        It depends on the targets only, so a policy and its reference can share it."""
        B, L = target_ids.shape
        state = self.initial(B, target_ids.device)
        masks = []
        for j in range(L):
            m = self.mask(state)  # (B, V)
            outside = ~m.gather(1, target_ids[:, j, None])  # (B, 1): this token leaves the language
            masks.append(m | outside)
            state = self.advance(state, target_ids[:, j], m)
        return torch.stack(masks, dim=1)  # (B, L, V)

    def constrain_sequence(self, logits: torch.Tensor, target_ids: torch.Tensor,
                           allowed: torch.Tensor | None = None) -> torch.Tensor:
        """Teacher-forced logits (B, L, V), position j predicting target_ids[:, j] -> masked logits;
        `allowed`: sequence_mask(target_ids), when the caller has it already."""
        allowed = self.sequence_mask(target_ids) if allowed is None else allowed
        return logits.masked_fill(~allowed, MASKED_LOGIT)
