"""Rollout schema: exact round trips, every rejection reason, and a decoder that never raises."""
import struct

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magnified.io.rollout import (REJECT_REASONS, SCHEMA_VERSION, RolloutData, decode_rollouts, encode_png,
                               encode_rollouts, messages, png_size)
from magnified.io.rollout_example import example_rollout

VOCAB = 512
RASTER = 128


def _decode(payload, **kw):
    return decode_rollouts(payload, VOCAB, RASTER, **kw)


def _tampered(**fields):
    """A serialised single Rollout with some proto fields overwritten."""
    msg = example_rollout(3).to_proto()
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg.SerializeToString()


def test_batch_round_trip_is_exact():
    rollouts = [example_rollout(i, actor_id=f"a{i % 2}", policy_version=i) for i in range(5)]
    decoded, rejected = _decode(encode_rollouts(rollouts))
    assert rejected == {}
    assert len(decoded) == 5
    assert all(a.equals(b) for a, b in zip(rollouts, decoded))
    assert [r.policy_version for r in decoded] == [0, 1, 2, 3, 4]


def test_single_rollout_message_decodes_too():
    r = example_rollout(7, num_agents=0, num_waypoints=0, num_tokens=1)
    payload = r.to_proto().SerializeToString()
    assert payload[0] == 0x08 and encode_rollouts([r])[0] == 0x0A
    decoded, rejected = _decode(payload)
    assert rejected == {} and decoded[0].equals(r)


def test_raster_png_keeps_rgb_order():
    r = example_rollout(1)
    png = r.to_proto().raster_png
    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(bgr[:, :, 2], r.raster[:, :, 0])  # red channel = roadgraph
    assert png_size(png) == (RASTER, RASTER)


def test_rolloutdata_rejects_bad_shapes():
    r = example_rollout(0)
    with pytest.raises(ValueError, match="token_rewards"):
        RolloutData(**{**r.__dict__, "token_rewards": r.token_rewards[:-1]})
    with pytest.raises(ValueError, match="waypoints"):
        RolloutData(**{**r.__dict__, "waypoints": np.zeros((4, 3))})


NAN = struct.pack("<f", float("nan"))
INF = struct.pack("<f", float("inf"))
GOOD = example_rollout(3).to_proto()
T, K = len(GOOD.output_ids) // 4, GOOD.num_waypoints


@pytest.mark.parametrize("payload, reason", [
    (b"\x0a\xff\xff\xff\x0f", "decode"),                                      # truncated batch
    (b"\x08\x01\x12\x05ab", "decode"),                                        # truncated rollout
    (b"", "decode"),
    (_tampered(raster_png=b"not a png at all" * 4), "decode"),
    (_tampered(schema_version=SCHEMA_VERSION + 1), "schema_version"),
    (_tampered(token_rewards=NAN + GOOD.token_rewards[4:]), "nonfinite"),
    (_tampered(sample_logprobs=GOOD.sample_logprobs[:-4] + INF), "nonfinite"),
    (_tampered(waypoints=NAN * (2 * K)), "nonfinite"),
    (_tampered(agent_boxes=INF + GOOD.agent_boxes[4:]), "nonfinite"),
    (_tampered(output_ids=struct.pack("<i", VOCAB) + GOOD.output_ids[4:]), "token_out_of_vocab"),
    (_tampered(prompt_ids=struct.pack("<i", -1) + GOOD.prompt_ids[4:]), "token_out_of_vocab"),
    (_tampered(sample_logprobs=GOOD.sample_logprobs[:-4]), "length_mismatch"),
    (_tampered(output_ids=GOOD.output_ids + b"\x00"), "length_mismatch"),
    (_tampered(num_waypoints=K + 1), "length_mismatch"),
    (_tampered(offroad=GOOD.offroad[:-1]), "length_mismatch"),
    (_tampered(raster_height=RASTER - 1), "length_mismatch"),                 # PNG header disagrees
    (_tampered(num_agents=GOOD.num_agents + 1), "length_mismatch"),
    (_tampered(raster_height=RASTER * 100, raster_width=RASTER * 100), "oversized"),
    (_tampered(num_waypoints=2**31), "oversized"),                            # huge declared length
    (_tampered(output_ids=b"\x00" * 4 * 10_000), "oversized"),
    (_tampered(actor_id="x" * 10_000), "oversized"),
])
def test_each_rejection_reason(payload, reason):
    assert reason in REJECT_REASONS
    decoded, rejected = _decode(payload)
    assert decoded == []
    assert rejected == {reason: 1}


def test_png_bomb_is_refused_before_decoding():
    """A tiny PNG whose header claims 60000x60000 px is refused from the declared size alone."""
    png = bytearray(encode_png(np.zeros((8, 8, 3), np.uint8)))
    png[16:24] = struct.pack(">II", 60000, 60000)
    _, rejected = _decode(_tampered(raster_png=bytes(png), raster_height=60000, raster_width=60000))
    assert rejected == {"oversized": 1}
    _, rejected = _decode(_tampered(raster_png=bytes(png)))  # declared 128x128, header says otherwise
    assert rejected == {"length_mismatch": 1}


def test_payload_and_batch_limits():
    payload = encode_rollouts([example_rollout(i) for i in range(3)])
    assert _decode(payload, max_payload_bytes=len(payload) - 1)[1] == {"oversized": 1}
    assert _decode(payload, max_batch=2)[1] == {"oversized": 1}


def test_bad_rollouts_in_a_batch_do_not_spoil_good_ones():
    batch = messages()["magnified.RolloutBatch"]()
    batch.rollouts.add().CopyFrom(GOOD)
    bad = batch.rollouts.add()
    bad.CopyFrom(GOOD)
    bad.schema_version = 99
    nan = batch.rollouts.add()
    nan.CopyFrom(GOOD)
    nan.token_rewards = NAN * T
    batch.rollouts.add().CopyFrom(GOOD)
    decoded, rejected = _decode(batch.SerializeToString())
    assert len(decoded) == 2
    assert rejected == {"schema_version": 1, "nonfinite": 1}


def test_vocab_check_can_be_skipped():
    payload = _tampered(output_ids=struct.pack("<i", 10**6) + GOOD.output_ids[4:])
    decoded, rejected = decode_rollouts(payload, None, RASTER)
    assert len(decoded) == 1 and rejected == {}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2048))
def test_random_bytes_never_raise(payload):
    decoded, rejected = _decode(payload)
    assert set(rejected) <= set(REJECT_REASONS)
    for r in decoded:
        r.validate()


VALID = encode_rollouts([example_rollout(11), example_rollout(12)])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 255)), min_size=1, max_size=8),
       st.integers(1, len(VALID)))
def test_mutated_payloads_never_raise(flips, cut):
    payload = bytearray(VALID[:cut])
    for pos, value in flips:
        if pos < len(payload):
            payload[pos] = value
    decoded, rejected = _decode(bytes(payload))
    assert set(rejected) <= set(REJECT_REASONS)
    assert len(decoded) + sum(rejected.values()) >= 1  # every message is either kept or counted
    for r in decoded:
        r.validate()
        assert np.isfinite(r.token_rewards).all() and (r.output_ids < VOCAB).all()


def test_schema_2_carries_the_group_and_the_waypoint_spans_and_schema_1_still_reads():
    from magnified.io.rollout import READABLE_VERSIONS, SCHEMA_VERSION, RolloutData, RolloutLimits, RolloutRejected

    r = example_rollout(5)
    assert SCHEMA_VERSION >= 2 and r.group_id and len(r.waypoint_token_ends) == r.num_waypoints
    back = RolloutData.from_proto(r.to_proto(), RolloutLimits())
    assert back.equals(r) and back.group_id == r.group_id
    old = r.to_proto()  # as a schema-1 writer sent it: no group, no spans
    old.schema_version, old.group_id, old.waypoint_token_ends = 1, "", b""
    read = RolloutData.from_proto(old, RolloutLimits())
    assert 1 in READABLE_VERSIONS and read.group_id == "" and read.waypoint_token_ends.shape == (0,)
    bad = r.to_proto()
    bad.waypoint_token_ends = np.asarray(r.waypoint_token_ends[::-1], "<i4").tobytes()  # falling
    with pytest.raises(RolloutRejected) as e:
        RolloutData.from_proto(bad, RolloutLimits())
    assert e.value.reason == "length_mismatch"
    future = r.to_proto()
    future.schema_version = SCHEMA_VERSION + 1
    with pytest.raises(RolloutRejected):
        RolloutData.from_proto(future, RolloutLimits())


def test_schema_3_carries_the_closed_loop_fields_and_schema_2_still_reads():
    from dataclasses import replace

    from magnified.io.rollout import SCHEMA_VERSION, RolloutData, RolloutLimits, RolloutRejected

    r = replace(example_rollout(6), mode="closed_loop", episode_id="actor0:3:1:0", replan_index=2,
                executed_xy=np.array([[0.5, 0.0], [1.0, 0.1], [1.5, 0.1]], np.float32))
    assert SCHEMA_VERSION >= 3
    back = RolloutData.from_proto(r.to_proto(), RolloutLimits())
    assert back.equals(r) and back.executed_xy.shape == (3, 2) and back.replan_index == 2
    old = example_rollout(6).to_proto()  # as a schema-2 writer sent it: none of the closed-loop fields
    old.schema_version = 2
    read = RolloutData.from_proto(old, RolloutLimits())
    assert read.mode == "" and read.episode_id == "" and read.executed_xy.shape == (0, 2)
    for field, value, reason in (("mode", "sideways", "decode"), ("num_executed", 4, "length_mismatch"),
                                 ("executed_xy", np.full(6, np.nan, "<f4").tobytes(), "nonfinite")):
        bad = r.to_proto()
        setattr(bad, field, value)
        with pytest.raises(RolloutRejected) as e:
            RolloutData.from_proto(bad, RolloutLimits())
        assert e.value.reason == reason, field


def test_schema_4_carries_the_alternatives_and_schema_3_still_reads():
    from dataclasses import replace

    from magnified.io.rollout import SCHEMA_VERSION, RolloutData, RolloutLimits, RolloutRejected

    r = replace(example_rollout(7), alt_positions=np.array([0, 0, 2], np.int32),
                alt_token_ids=np.array([5, 6, 7], np.int32), alt_reward_deltas=np.array([0.0, -0.5, 0.25], np.float32))
    assert SCHEMA_VERSION >= 4
    back = RolloutData.from_proto(r.to_proto(), RolloutLimits(vocab_size=512))
    assert back.equals(r) and back.alt_reward_deltas.tolist() == [0.0, -0.5, 0.25]
    old = example_rollout(7).to_proto()  # as a schema-3 writer sent it: no alternatives
    old.schema_version = 3
    read = RolloutData.from_proto(old, RolloutLimits())
    assert read.alt_positions.shape == read.alt_token_ids.shape == read.alt_reward_deltas.shape == (0,)
    for field, value, reason in (("num_alternatives", 4, "length_mismatch"),
                                 ("alt_positions", np.array([0, 0, 10**6], "<i4").tobytes(), "length_mismatch"),
                                 ("alt_token_ids", np.array([0, 0, 10**6], "<i4").tobytes(), "token_out_of_vocab"),
                                 ("alt_reward_deltas", np.full(3, np.inf, "<f4").tobytes(), "nonfinite"),
                                 ("num_alternatives", 10**9, "oversized")):
        bad = r.to_proto()
        setattr(bad, field, value)
        with pytest.raises(RolloutRejected) as e:
            RolloutData.from_proto(bad, RolloutLimits(vocab_size=512))
        assert e.value.reason == reason, field
    with pytest.raises(ValueError, match="alt_token_ids"):
        replace(r, alt_token_ids=np.array([5], np.int32))


def test_schema_5_carries_the_decoding_and_schema_4_still_reads():
    from dataclasses import replace

    from magnified.io.rollout import SCHEMA_VERSION, RolloutData, RolloutLimits, RolloutRejected

    r = replace(example_rollout(8), decoding="median")
    assert SCHEMA_VERSION == 5
    back = RolloutData.from_proto(r.to_proto(), RolloutLimits())
    assert back.equals(r) and back.decoding == "median"
    old = example_rollout(8).to_proto()  # as a schema-4 writer sent it: no decoding
    old.schema_version = 4
    assert RolloutData.from_proto(old, RolloutLimits()).decoding == ""
    bad = r.to_proto()
    bad.decoding = "greedy"
    with pytest.raises(RolloutRejected) as e:
        RolloutData.from_proto(bad, RolloutLimits())
    assert e.value.reason == "decode"
    with pytest.raises(ValueError, match="decoding"):
        replace(r, decoding="beam")
