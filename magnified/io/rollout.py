"""Rollout schema: the in-memory RolloutData, its protobuf form, and a validating decoder that never raises."""
from __future__ import annotations

import dataclasses
import math
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from magnified.io.protos import load_messages
from magnified.errors import MagnifiedError

SCHEMA_VERSION = 5  # 2 added group_id and waypoint_token_ends; 3 the closed-loop fields (mode ... executed_xy);
# 4 the counterfactual integer tokens (alt_positions, alt_token_ids, alt_reward_deltas); 5 decoding
READABLE_VERSIONS = (1, 2, 3, 4, 5)  # what the decoder accepts: old archives still read
MODES = ("", "closed_loop")  # a rollout's mode: "" is open loop
DECODINGS = ("", "median")  # how its plan was decoded: "" sampled at rl.temperature, "median" the median plan
PROTO_PATH = Path(__file__).resolve().parent / "protos" / "rollout.proto"

# Every reason a rollout can be rejected for, in the order the decoder checks them.
REJECT_REASONS = ("decode", "oversized", "schema_version", "length_mismatch", "token_out_of_vocab",
                  "nonfinite", "key_mismatch")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_MAX_NAME_CHARS = 256  # run, actor_id, scene_id, reward-term names
_MAX_STATUS_CHARS = 4096  # parse_status
_MAX_EXECUTED_STEPS = 10_000  # executed_xy rows (a drive's horizon is far shorter)
_MAX_REWARD_TERMS = 64
_MAX_ALTERNATIVES = 64  # per output token


def messages() -> dict[str, type]:
    """{full_name: class} of magnified/io/protos/rollout.proto (Rollout, RolloutBatch, WeightsInfo)."""
    return load_messages(PROTO_PATH)


class RolloutRejected(MagnifiedError, ValueError):
    """A rollout message failed validation; `reason` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class RolloutLimits:
    """Bounds a received rollout must respect. vocab_size None skips the vocabulary check (archives)."""

    vocab_size: int | None = None
    max_raster_px: int = 2048  # largest raster side [px]
    max_prompt_tokens: int = 8192
    max_output_tokens: int = 8192
    max_waypoints: int = 8192
    max_agents: int = 4096
    max_payload_bytes: int = 256 * 2**20  # one Zenoh message [bytes]
    max_batch: int = 4096  # rollouts in one RolloutBatch

    @classmethod
    def from_config(cls, cfg, vocab_size: int) -> RolloutLimits:
        """Limits of a learner running `cfg` (a magnified.config.Config) with a tokenizer of `vocab_size`."""
        return cls(vocab_size=vocab_size, max_raster_px=cfg.raster.raster_px,
                   max_prompt_tokens=cfg.model.max_prompt_tokens, max_output_tokens=cfg.model.max_output_tokens,
                   max_waypoints=cfg.model.max_output_tokens,  # a waypoint takes more than one token
                   max_payload_bytes=min(cfg.transport.max_message_mb, 256) * 2**20)


@dataclass(frozen=True)
class RolloutData:
    """One sampled plan for one scene, with its rewards. Frame: ego-centred at the current time, +x forward.

    raster (H, W, 3) uint8 RGB BEV raster; prompt_ids (P,) int32; output_ids (T,) int32 (EOS included);
    sample_logprobs (T,) float32 [nats] under the sampling policy; token_rewards (T,) float32;
    waypoints (K, 2) float32 [m]; overlap_counts (K,) int32 c_t; offroad (K,) bool I_t;
    ego_box (5,) and agent_boxes (A, 5) float32 rows of x, y, length, width [m], heading [rad] at t0;
    reward_terms {name: summed value}; created_unix_ns [ns];
    group_id: the plans sampled for one scene share it ("" when unknown, schema 1);
    waypoint_token_ends (K,) int32: the token holding waypoint k's reward, waypoint k's tokens being
    (end[k-1], end[k]] (empty when unknown, schema 1).
    Closed loop (schema 3): mode "closed_loop", the drive's episode_id, the plan's replan_index and
    executed_xy (N, 2) float32 [m], the path driven on it at 10 Hz (same frame); open loop: "", "", 0, (0, 2).
    Schema 4: alt_positions, alt_token_ids (M,) int32 and alt_reward_deltas (M,) float32, the plan's reward change
    had alt_token_ids[m] been written at output position alt_positions[m] (magnified.rl.alternatives; M = 0 off).
    Schema 5: decoding "" (sampled) or "median" (actor.median_plans: the median plan, which trains through its
    alternatives only, never as a sample).
    """

    run: str
    actor_id: str
    policy_version: int
    scene_id: str
    time_index: int
    seed: int
    raster: np.ndarray
    prompt_ids: np.ndarray
    output_ids: np.ndarray
    sample_logprobs: np.ndarray
    token_rewards: np.ndarray
    waypoints: np.ndarray
    overlap_counts: np.ndarray
    offroad: np.ndarray
    parse_ok: bool
    parse_status: str = "ok"
    ego_box: np.ndarray = field(default_factory=lambda: np.zeros(5, np.float32))
    agent_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5), np.float32))
    reward_terms: dict = field(default_factory=dict)
    created_unix_ns: int = field(default_factory=time.time_ns)
    group_id: str = ""
    waypoint_token_ends: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    mode: str = ""
    episode_id: str = ""
    replan_index: int = 0
    executed_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    alt_positions: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    alt_token_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    alt_reward_deltas: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    decoding: str = ""

    _DTYPES = {"raster": np.uint8, "prompt_ids": np.int32, "output_ids": np.int32, "sample_logprobs": np.float32,
               "token_rewards": np.float32, "waypoints": np.float32, "overlap_counts": np.int32, "offroad": bool,
               "ego_box": np.float32, "agent_boxes": np.float32, "waypoint_token_ends": np.int32,
               "executed_xy": np.float32, "alt_positions": np.int32, "alt_token_ids": np.int32,
               "alt_reward_deltas": np.float32}

    def __post_init__(self) -> None:
        for name, dtype in self._DTYPES.items():
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        # float32, as on the wire, so a round trip is exact
        object.__setattr__(self, "reward_terms", {str(k): float(np.float32(v)) for k, v in self.reward_terms.items()})
        self.validate()

    @property
    def num_tokens(self) -> int:
        return int(self.output_ids.shape[0])

    @property
    def num_waypoints(self) -> int:
        return int(self.waypoints.shape[0])

    def validate(self) -> None:
        """Check shapes; raise ValueError naming the field."""
        t = self.output_ids.shape[0] if self.output_ids.ndim == 1 else -1
        k = self.waypoints.shape[0] if self.waypoints.ndim == 2 else -1
        expected = {"raster": (None, None, 3), "prompt_ids": (None,), "output_ids": (None,),
                    "sample_logprobs": (t,), "token_rewards": (t,), "waypoints": (None, 2), "overlap_counts": (k,),
                    "offroad": (k,), "ego_box": (5,), "agent_boxes": (None, 5), "executed_xy": (None, 2),
                    "alt_positions": (None,), "alt_token_ids": self.alt_positions.shape,
                    "alt_reward_deltas": self.alt_positions.shape}
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
                raise ValueError(f"RolloutData.{name} has shape {got}, expected {shape} (None: any)")
        if self.raster.shape[0] < 1 or self.raster.shape[1] < 1:
            raise ValueError(f"RolloutData.raster is empty: shape {self.raster.shape}")
        ends = self.waypoint_token_ends
        if ends.ndim != 1 or ends.shape[0] not in (0, k):
            raise ValueError(f"RolloutData.waypoint_token_ends has shape {ends.shape}, expected (0,) or ({k},)")
        if ends.size and (ends.min() < 0 or ends.max() >= t or np.any(np.diff(ends) <= 0)):
            raise ValueError("RolloutData.waypoint_token_ends must rise strictly within the output tokens")
        if self.alt_positions.size and (self.alt_positions.min() < 0 or self.alt_positions.max() >= t):
            raise ValueError("RolloutData.alt_positions must lie within the output tokens")
        if self.mode not in MODES:
            raise ValueError(f"RolloutData.mode is {self.mode!r}, expected one of {MODES}")
        if self.decoding not in DECODINGS:
            raise ValueError(f"RolloutData.decoding is {self.decoding!r}, expected one of {DECODINGS}")

    def equals(self, other: RolloutData) -> bool:
        """Field-by-field equality (arrays compared exactly, NaN equal to NaN)."""
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or not np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
                    return False
            elif a != b:
                return False
        return True

    def to_proto(self):
        """The magnified.Rollout message (raster as PNG, arrays as little-endian raw bytes)."""
        msg = messages()["magnified.Rollout"](
            schema_version=SCHEMA_VERSION, run=self.run, actor_id=self.actor_id,
            policy_version=int(self.policy_version), scene_id=self.scene_id, time_index=int(self.time_index),
            seed=int(self.seed), created_unix_ns=int(self.created_unix_ns),
            raster_png=encode_png(self.raster), raster_height=self.raster.shape[0], raster_width=self.raster.shape[1],
            prompt_ids=_le(self.prompt_ids, "<i4"), output_ids=_le(self.output_ids, "<i4"),
            sample_logprobs=_le(self.sample_logprobs, "<f4"), token_rewards=_le(self.token_rewards, "<f4"),
            waypoints=_le(self.waypoints, "<f4"), num_waypoints=self.num_waypoints,
            overlap_counts=_le(self.overlap_counts, "<i4"), offroad=self.offroad.astype(np.uint8).tobytes(),
            parse_ok=bool(self.parse_ok), parse_status=self.parse_status,
            ego_box=_le(self.ego_box, "<f4"), agent_boxes=_le(self.agent_boxes, "<f4"),
            num_agents=self.agent_boxes.shape[0], group_id=self.group_id,
            waypoint_token_ends=_le(self.waypoint_token_ends, "<i4"), mode=self.mode, episode_id=self.episode_id,
            replan_index=int(self.replan_index), executed_xy=_le(self.executed_xy, "<f4"),
            num_executed=self.executed_xy.shape[0], alt_positions=_le(self.alt_positions, "<i4"),
            alt_token_ids=_le(self.alt_token_ids, "<i4"), alt_reward_deltas=_le(self.alt_reward_deltas, "<f4"),
            num_alternatives=self.alt_positions.shape[0], decoding=self.decoding)
        msg.reward_terms.update(self.reward_terms)
        return msg

    @classmethod
    def from_proto(cls, msg, limits: RolloutLimits = RolloutLimits()) -> RolloutData:
        """Validate a magnified.Rollout and convert it; raise RolloutRejected with a reason otherwise."""
        return _from_proto(msg, limits)


# ----------------------------------------------------------------------------- encoding


def _le(array: np.ndarray, dtype: str) -> bytes:
    return np.ascontiguousarray(array, dtype=dtype).tobytes()


def encode_png(raster: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes (viewers show R as red)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(raster[:, :, ::-1]))  # cv2 wants BGR
    if not ok:
        raise ValueError(f"cannot PNG-encode a raster of shape {raster.shape}")
    return buf.tobytes()


def png_size(data: bytes) -> tuple[int, int] | None:
    """(height, width) from an 8-bit RGB PNG's IHDR without decoding it; None if it is not one."""
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    width, height, bit_depth, color_type = struct.unpack(">IIBB", data[16:26])
    if bit_depth != 8 or color_type != 2:
        return None
    return height, width


def decode_png(data: bytes, height: int, width: int) -> np.ndarray:
    """PNG bytes -> (H, W, 3) uint8 RGB, checking the header's size against (height, width) first."""
    size = png_size(data)
    if size is None:
        raise RolloutRejected("decode", "raster_png is not an 8-bit RGB PNG")
    if size != (height, width):
        raise RolloutRejected("length_mismatch", f"raster_png is {size}, declared ({height}, {width})")
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error as e:
        raise RolloutRejected("decode", f"raster_png does not decode: {e}") from None
    if bgr is None or bgr.shape != (height, width, 3):
        raise RolloutRejected("decode", "raster_png does not decode")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def encode_rollouts(rollouts: list[RolloutData]) -> bytes:
    """Serialise rollouts as one magnified.RolloutBatch."""
    batch = messages()["magnified.RolloutBatch"]()
    batch.rollouts.extend(r.to_proto() for r in rollouts)
    return batch.SerializeToString()


# ----------------------------------------------------------------------------- decoding


def decode_rollouts(payload: bytes, vocab_size: int | None, max_raster_px: int,
                    **limits) -> tuple[list[RolloutData], Counter]:
    """Decode a RolloutBatch (or a single Rollout) into valid rollouts and a Counter of rejection reasons.

    `limits` are further RolloutLimits fields. Never raises on any payload.
    """
    return decode_with_limits(payload, RolloutLimits(vocab_size=vocab_size, max_raster_px=max_raster_px, **limits))


def decode_with_limits(payload: bytes, limits: RolloutLimits) -> tuple[list[RolloutData], Counter]:
    """decode_rollouts with a RolloutLimits. A Rollout starts with byte 0x08 (field 1, varint), a batch with 0x0A."""
    rejected: Counter = Counter()
    try:
        if len(payload) > limits.max_payload_bytes:
            rejected["oversized"] += 1
            return [], rejected
        if not payload:
            rejected["decode"] += 1
            return [], rejected
        msgs = messages()
        if payload[0] == 0x0A:
            batch = msgs["magnified.RolloutBatch"].FromString(payload)
            if len(batch.rollouts) > limits.max_batch:
                rejected["oversized"] += 1
                return [], rejected
            items = list(batch.rollouts)
        else:
            items = [msgs["magnified.Rollout"].FromString(payload)]
    except Exception:  # protobuf's DecodeError and anything else a hostile payload provokes
        rejected["decode"] += 1
        return [], rejected
    accepted = []
    for msg in items:
        try:
            accepted.append(_from_proto(msg, limits))
        except RolloutRejected as e:
            rejected[e.reason] += 1
        except Exception:
            rejected["decode"] += 1
    return accepted, rejected


def decode_from_key(payload: bytes, limits: RolloutLimits, run: str,
                    actor_id: str) -> tuple[list[RolloutData], Counter]:
    """decode_with_limits for a payload that arrived on magnified/<run>/rollouts/<actor_id>.

    A peer may only speak for itself: a rollout whose own run or actor id differs from the key's is rejected
    as key_mismatch. Never raises on any payload.
    """
    rollouts, rejected = decode_with_limits(payload, limits)
    kept = [r for r in rollouts if r.run == run and r.actor_id == actor_id]
    if len(kept) < len(rollouts):
        rejected["key_mismatch"] += len(rollouts) - len(kept)
    return kept, rejected


def _check(ok: bool, reason: str, detail: str) -> None:
    if not ok:
        raise RolloutRejected(reason, detail)


def _array(data: bytes, dtype: str, name: str, count: int | None = None) -> np.ndarray:
    itemsize = np.dtype(dtype).itemsize
    _check(len(data) % itemsize == 0, "length_mismatch", f"{name} has {len(data)} bytes, not a multiple of {itemsize}")
    _check(count is None or len(data) == count * itemsize, "length_mismatch",
           f"{name} has {len(data) // itemsize} values, expected {count}")
    return np.frombuffer(data, dtype).astype(dtype[1:], copy=True)


def _from_proto(m, limits: RolloutLimits) -> RolloutData:
    _check(m.schema_version in READABLE_VERSIONS, "schema_version",
           f"schema_version {m.schema_version}, expected one of {READABLE_VERSIONS}")
    # Sizes first: nothing below allocates more than the limits allow.
    for name in ("run", "actor_id", "scene_id", "group_id", "mode", "episode_id", "decoding"):
        _check(len(getattr(m, name)) <= _MAX_NAME_CHARS, "oversized", f"{name} longer than {_MAX_NAME_CHARS}")
    _check(len(m.parse_status) <= _MAX_STATUS_CHARS, "oversized", "parse_status too long")
    _check(max(m.raster_height, m.raster_width) <= limits.max_raster_px, "oversized",
           f"raster {m.raster_height}x{m.raster_width} beyond {limits.max_raster_px} px")
    _check(len(m.raster_png) <= 3 * m.raster_height * m.raster_width + 2**20, "oversized", "raster_png too large")
    _check(len(m.prompt_ids) <= 4 * limits.max_prompt_tokens, "oversized", "prompt beyond max_prompt_tokens")
    for name in ("output_ids", "sample_logprobs", "token_rewards"):
        _check(len(getattr(m, name)) <= 4 * limits.max_output_tokens, "oversized", f"{name} beyond max_output_tokens")
    _check(m.num_waypoints <= limits.max_waypoints, "oversized", f"num_waypoints {m.num_waypoints} beyond limit")
    _check(m.num_agents <= limits.max_agents, "oversized", f"num_agents {m.num_agents} beyond limit")
    _check(m.num_executed <= _MAX_EXECUTED_STEPS, "oversized", f"num_executed {m.num_executed} beyond limit")
    _check(m.num_alternatives <= _MAX_ALTERNATIVES * limits.max_output_tokens, "oversized",
           f"num_alternatives {m.num_alternatives} beyond limit")
    _check(m.mode in MODES, "decode", f"mode {m.mode!r}, expected one of {MODES}")
    _check(m.decoding in DECODINGS, "decode", f"decoding {m.decoding!r}, expected one of {DECODINGS}")
    _check(len(m.reward_terms) <= _MAX_REWARD_TERMS, "oversized", "too many reward terms")
    _check(all(len(k) <= _MAX_NAME_CHARS for k in m.reward_terms), "oversized", "reward term name too long")
    # Lengths.
    _check(m.raster_height > 0 and m.raster_width > 0, "length_mismatch", "raster has no pixels")
    prompt_ids = _array(m.prompt_ids, "<i4", "prompt_ids")
    output_ids = _array(m.output_ids, "<i4", "output_ids")
    t = output_ids.shape[0]
    sample_logprobs = _array(m.sample_logprobs, "<f4", "sample_logprobs", t)
    token_rewards = _array(m.token_rewards, "<f4", "token_rewards", t)
    k = m.num_waypoints
    waypoints = _array(m.waypoints, "<f4", "waypoints", 2 * k).reshape(k, 2)
    overlap_counts = _array(m.overlap_counts, "<i4", "overlap_counts", k)
    offroad = _array(m.offroad, "|u1", "offroad", k) != 0
    ego_box = _array(m.ego_box, "<f4", "ego_box", 5)
    agent_boxes = _array(m.agent_boxes, "<f4", "agent_boxes", 5 * m.num_agents).reshape(m.num_agents, 5)
    ends = _array(m.waypoint_token_ends, "<i4", "waypoint_token_ends", k if m.waypoint_token_ends else 0)
    _check(ends.size == 0 or (ends.min() >= 0 and ends.max() < t and bool(np.all(np.diff(ends) > 0))),
           "length_mismatch", "waypoint_token_ends do not rise strictly within the output tokens")
    executed_xy = _array(m.executed_xy, "<f4", "executed_xy", 2 * m.num_executed).reshape(m.num_executed, 2)
    alt_positions = _array(m.alt_positions, "<i4", "alt_positions", m.num_alternatives)
    alt_token_ids = _array(m.alt_token_ids, "<i4", "alt_token_ids", m.num_alternatives)
    alt_reward_deltas = _array(m.alt_reward_deltas, "<f4", "alt_reward_deltas", m.num_alternatives)
    _check(alt_positions.size == 0 or (alt_positions.min() >= 0 and alt_positions.max() < t), "length_mismatch",
           "alt_positions outside the output tokens")
    # Values.
    if limits.vocab_size is not None:
        for name, ids in (("prompt_ids", prompt_ids), ("output_ids", output_ids), ("alt_token_ids", alt_token_ids)):
            _check(ids.size == 0 or (ids.min() >= 0 and ids.max() < limits.vocab_size), "token_out_of_vocab",
                   f"{name} outside [0, {limits.vocab_size})")
    for name, values in (("sample_logprobs", sample_logprobs), ("token_rewards", token_rewards),
                         ("waypoints", waypoints), ("ego_box", ego_box), ("agent_boxes", agent_boxes),
                         ("executed_xy", executed_xy), ("alt_reward_deltas", alt_reward_deltas)):
        _check(bool(np.isfinite(values).all()), "nonfinite", f"{name} holds NaN or inf")
    _check(all(math.isfinite(v) for v in m.reward_terms.values()), "nonfinite", "reward_terms hold NaN or inf")
    raster = decode_png(m.raster_png, m.raster_height, m.raster_width)  # the costliest check goes last
    return RolloutData(
        run=m.run, actor_id=m.actor_id, policy_version=m.policy_version, scene_id=m.scene_id,
        time_index=m.time_index, seed=m.seed, raster=raster, prompt_ids=prompt_ids, output_ids=output_ids,
        sample_logprobs=sample_logprobs, token_rewards=token_rewards, waypoints=waypoints,
        overlap_counts=overlap_counts, offroad=offroad, parse_ok=m.parse_ok, parse_status=m.parse_status,
        ego_box=ego_box, agent_boxes=agent_boxes, reward_terms=dict(m.reward_terms),
        created_unix_ns=m.created_unix_ns, group_id=m.group_id, waypoint_token_ends=ends, mode=m.mode,
        episode_id=m.episode_id, replan_index=m.replan_index, executed_xy=executed_xy, alt_positions=alt_positions,
        alt_token_ids=alt_token_ids, alt_reward_deltas=alt_reward_deltas, decoding=m.decoding)
