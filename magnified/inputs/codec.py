"""Trajectory text codec: waypoints <-> "x, y and x, y ...", token alignment, upsampling, targets."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from magnified.config import TrajectoryConfig
from magnified.types.scene import Scene

WAYPOINT_SEPARATOR = " and "
COORD_SEPARATOR = ", "
STATUSES = ("ok", "too_few", "too_many", "malformed", "implausible")

# ASCII digits only: Python's \d also matches other scripts' digits, which float() would accept.
_NUMBER = re.compile(r"-?[0-9]+(?:\.[0-9]+)?")
_COMMA = re.compile(r"[ \t]*,[ \t]*")
_AND = re.compile(r"[ \t]+and[ \t]+")
_SPACE = re.compile(r"\s*")
_NUMBER_PREFIX = r"-?(?:[0-9]+(?:\.[0-9]*)?)?"
_WAYPOINT_PREFIX = re.compile(rf"{_NUMBER_PREFIX}(?:[ \t]*,[ \t]*{_NUMBER_PREFIX})?")


def format_number(value: float, decimals: int = 2) -> str:
    """`value` with `decimals` decimals; a negative zero is written without its sign."""
    text = f"{value:.{decimals}f}"
    if text.startswith("-") and not text.strip("-0."):
        text = text[1:]
    return text


def encode_plan(xy: np.ndarray, decimals: int = 2) -> str:
    """(N, 2) [m] waypoints -> "x, y and x, y and ..." (2 decimals, never "-0.00")."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"encode_plan expects (N, 2) waypoints, got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("encode_plan: waypoints hold NaN or inf")
    return WAYPOINT_SEPARATOR.join(
        f"{format_number(x, decimals)}{COORD_SEPARATOR}{format_number(y, decimals)}" for x, y in xy.tolist())


@dataclass(frozen=True)
class DecodeResult:
    """What decode_plan read from a model's text.

    xy          (K, 2) float64 [m]: the waypoints parsed, in order (at most num_waypoints)
    spans       (K, 2) int64: character span [start, end) of each parsed waypoint "x, y"
    status      "ok" | "too_few" | "too_many" | "malformed" | "implausible" (check_plausible)
    error_char  character index where parsing failed (len(text) when the text ended early);
                None when status is "ok"
    text_len    len(text)
    """

    xy: np.ndarray
    spans: np.ndarray
    status: str
    error_char: int | None
    text_len: int

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def num_parsed(self) -> int:
        return int(self.xy.shape[0])


def _result(points: list, spans: list, status: str, error_char: int | None, text: str) -> DecodeResult:
    xy = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return DecodeResult(xy=xy, spans=np.asarray(spans, dtype=np.int64).reshape(-1, 2), status=status,
                        error_char=error_char, text_len=len(text))


def _number(text: str, pos: int) -> tuple[float, int] | None:
    """(value, end) of the number at pos, (nan, pos) for one too large for a float, None if none."""
    m = _NUMBER.match(text, pos)
    if m is None:
        return None
    value = float(m.group())
    return (value, m.end()) if math.isfinite(value) else (math.nan, pos)  # a huge digit string overflows


def _unfinished_waypoint(text: str, pos: int) -> bool:
    """Whether text[pos:] is only the unfinished beginning of a waypoint, like "3." or "3.1, -"."""
    return _WAYPOINT_PREFIX.fullmatch(text[pos:].rstrip()) is not None


def _unfinished_separator(text: str, pos: int) -> bool:
    """Whether text[pos:] is only the unfinished beginning of " and " (the text ended after it)."""
    return "and".startswith(text[pos:].strip())


def decode_plan(text: str, num_waypoints: int) -> DecodeResult:
    """Parse "x, y and x, y ..." leniently as to spaces; never raises on any string.

    Leading and trailing whitespace is ignored. Status:
      ok        exactly num_waypoints waypoints and nothing else;
      too_few   the text ends (cleanly, or inside an unfinished waypoint or " and") before
                num_waypoints waypoints; error_char = len(text);
      too_many  a separator follows the last expected waypoint; error_char = that separator;
      malformed anything else; error_char = the first offending character.
    xy keeps the complete waypoints before the failure (at most num_waypoints).
    """
    if not isinstance(text, str):
        return _result([], [], "malformed", 0, "")
    points: list[tuple[float, float]] = []
    spans: list[tuple[int, int]] = []
    end = len(text)

    def fail(pos: int, unfinished: bool) -> DecodeResult:
        if len(points) < num_waypoints and unfinished:
            return _result(points, spans, "too_few", end, text)
        return _result(points, spans, "malformed", pos, text)

    pos = _SPACE.match(text, 0).end()
    if num_waypoints <= 0:  # nothing is expected: any text is too much
        return _result([], [], "ok" if pos >= end else "too_many", None if pos >= end else pos, text)
    while True:
        start = pos
        x = _number(text, pos)
        if x is None or x[1] == pos:
            return fail(pos, x is None and _unfinished_waypoint(text, start))
        comma = _COMMA.match(text, x[1])
        if comma is None:
            return fail(x[1], _unfinished_waypoint(text, start))
        y = _number(text, comma.end())
        if y is None or y[1] == comma.end():
            return fail(comma.end(), y is None and _unfinished_waypoint(text, start))
        pos = y[1]
        points.append((x[0], y[0]))
        spans.append((start, pos))
        rest = _SPACE.match(text, pos).end()
        if rest >= end:
            if len(points) == num_waypoints:
                return _result(points, spans, "ok", None, text)
            return _result(points, spans, "too_few", end, text)
        sep = _AND.match(text, pos)
        if len(points) >= num_waypoints:  # anything but the end is one waypoint too many
            status = "too_many" if sep is not None or _unfinished_separator(text, rest) else "malformed"
            return _result(points[:num_waypoints], spans[:num_waypoints], status, rest, text)
        if sep is None:
            return fail(rest, _unfinished_separator(text, rest))
        pos = sep.end()


def check_plausible(decoded: DecodeResult, max_step_m: float) -> DecodeResult:
    """`decoded` cut before its first waypoint farther than max_step_m from the waypoint before it (the
    first one: from the origin, where the ego is now). Such a plan is status "implausible", with
    error_char at that waypoint's first character, so its reward and metrics treat the rest as unwritten.
    A jump no vehicle can make would otherwise escape the costs (far outside the map nothing overlaps,
    and the nearest road edge's side says nothing). max_step_m <= 0 turns the check off.
    """
    if max_step_m <= 0 or decoded.num_parsed == 0:
        return decoded
    prev = np.vstack([np.zeros((1, 2)), decoded.xy[:-1]])
    far = np.flatnonzero(np.hypot(*(decoded.xy - prev).T) > max_step_m)
    if far.size == 0:
        return decoded
    k = int(far[0])
    return DecodeResult(xy=decoded.xy[:k], spans=decoded.spans[:k], status="implausible",
                        error_char=int(decoded.spans[k, 0]), text_len=decoded.text_len)


@dataclass(frozen=True)
class Alignment:
    """Which output token each parsed waypoint's reward goes on.

    waypoint_token  (K,) int64: index of the token holding the last character of waypoint k, i.e.
                    the token just before its " and" (for the last waypoint, its own last token)
    failure_token   index of the token holding DecodeResult.error_char (the last token when the
                    failure is at the end of the text); None when parsing succeeded or there are
                    no tokens
    """

    waypoint_token: np.ndarray
    failure_token: int | None


def _covering_token(starts: np.ndarray, ends: np.ndarray, char: int) -> int:
    """Index of the last non-empty token covering `char`, else the first one starting after it."""
    nonempty = ends > starts
    hit = np.flatnonzero(nonempty & (starts <= char) & (char < ends))
    if hit.size:
        return int(hit[-1])
    after = np.flatnonzero(nonempty & (starts >= char))
    if after.size:
        return int(after[0])
    before = np.flatnonzero(nonempty & (starts <= char))
    return int(before[-1]) if before.size else len(starts) - 1


def align_tokens(decoded: DecodeResult, token_offsets: np.ndarray, num_waypoints: int) -> Alignment:
    """Map each parsed waypoint (and the failure, if any) to a token via character offsets.

    token_offsets: (L, 2) char [start, end) of each output token in the decoded text; works with
    any tokenizer (tokens that merge a digit with " and", or start with a space, included). Tokens
    with empty spans (special tokens such as EOS) are never chosen for a waypoint; an end-of-text
    failure goes on the last token, which is EOS when the caller includes it.
    """
    offsets = np.asarray(token_offsets, dtype=np.int64).reshape(-1, 2)
    starts, ends = offsets[:, 0], offsets[:, 1]
    num_tokens = len(offsets)
    k = min(decoded.num_parsed, num_waypoints)
    if num_tokens == 0:
        return Alignment(np.zeros(0, np.int64), None)
    waypoint_token = np.array([_covering_token(starts, ends, int(decoded.spans[i, 1]) - 1) for i in range(k)],
                              dtype=np.int64)
    failure = None
    if decoded.error_char is not None:
        at_end = decoded.error_char >= decoded.text_len or not np.any((ends > starts) & (ends > decoded.error_char))
        failure = num_tokens - 1 if at_end else _covering_token(starts, ends, decoded.error_char)
    return Alignment(waypoint_token, failure)


def upsample(xy: np.ndarray, from_hz: float, to_hz: float) -> np.ndarray:
    """(N, 2) waypoints at from_hz (the first at 1/from_hz s) -> (M, 2) at to_hz, M = N*to_hz/from_hz.

    Linear between waypoints, and from (0, 0) at t0 to the first one: 16 points at 2 Hz give 80 at
    10 Hz where point 5k+4 equals waypoint k.
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = len(xy)
    m = int(round(n * to_hz / from_hz))
    t_in = np.arange(0, n + 1) / from_hz  # (N+1,) [s], with t0 = 0
    t_out = np.arange(1, m + 1) / to_hz  # (M,) [s]
    pts = np.concatenate([np.zeros((1, 2)), xy])  # (N+1, 2)
    return np.stack([np.interp(t_out, t_in, pts[:, 0]), np.interp(t_out, t_in, pts[:, 1])], axis=-1)


def future_waypoints(scene: Scene, traj_cfg: TrajectoryConfig) -> tuple[np.ndarray, np.ndarray]:
    """The SDC's logged future at traj_cfg.output_hz in its frame at the current time (the target).

    Returns xy (N, 2) float64 [m] and valid (N,) bool; waypoint k is at (k+1)/output_hz s after
    t0, read from the log at sim_hz (linear between the two nearest steps when the rates do not
    divide). Invalid waypoints hold 0.
    """
    n = traj_cfg.num_waypoints
    frame = scene.ego_frame()
    t0 = scene.current_time_index
    step = (np.arange(n) + 1) * traj_cfg.sim_hz / traj_cfg.output_hz + t0  # (N,) fractional log index
    lo = np.floor(step + 1e-9).astype(np.int64)
    frac = np.clip(step - lo, 0.0, 1.0)
    hi = np.where(frac > 1e-9, lo + 1, lo)
    in_range = hi < scene.num_steps
    lo_c, hi_c = np.minimum(lo, scene.num_steps - 1), np.minimum(hi, scene.num_steps - 1)
    valid_row = scene.tracks.valid[scene.sdc_index]
    valid = in_range & valid_row[lo_c] & valid_row[hi_c]
    sdc = scene.sdc_xy  # (T, 2)
    xy = sdc[lo_c] * (1.0 - frac)[:, None] + sdc[hi_c] * frac[:, None]  # (N, 2) scene frame
    xy = frame.to_local(xy)
    return np.where(valid[:, None], xy, 0.0), valid
