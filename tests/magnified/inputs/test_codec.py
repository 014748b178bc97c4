"""Trajectory codec: format, round trips, statuses, reward-token alignment, upsampling, targets."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from magnified.config import TrajectoryConfig
from magnified.inputs.tokenizer import BuiltinTokenizer, HFTokenizer
from magnified.inputs.codec import (STATUSES, align_tokens, decode_plan, encode_plan, future_waypoints,
                                       upsample)
from tests.fixtures import straight_road_scene
from tests.magnified.inputs.test_tokenizer import train_hf_tokenizer

PLAN = "4.87, -0.44 and 5.23, -0.53 and 5.60, -0.64"


def test_encode_format_and_negative_zero():
    xy = np.array([[4.871, -0.444], [-0.004, 0.0049], [-0.0, -12.345678], [123.0, -0.001]])
    assert encode_plan(xy) == "4.87, -0.44 and 0.00, 0.00 and 0.00, -12.35 and 123.00, 0.00"
    assert encode_plan(np.zeros((0, 2))) == ""
    with pytest.raises(ValueError):
        encode_plan(np.array([[np.nan, 0.0]]))


def test_round_trip_within_half_a_centimetre():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-150, 150, size=(80, 2))
    out = decode_plan(encode_plan(xy), 80)
    assert out.status == "ok" and out.error_char is None
    assert np.max(np.abs(out.xy - xy)) <= 0.005 + 1e-9


@pytest.mark.parametrize("text,n,status,error_char,num_parsed", [
    ("1.00, 2.00", 1, "ok", None, 1),
    ("  1.00 ,2.00 and 3,4 \n", 2, "ok", None, 2),
    ("1.00, 2.00 and 3.00, 4.00", 1, "too_many", 11, 1),
    ("1.00, 2.00 and", 1, "too_many", 11, 1),
    ("1.00, 2.00", 2, "too_few", 10, 1),
    ("1.00, 2.00 and ", 2, "too_few", 15, 1),
    ("1.00, 2.00 and", 2, "too_few", 14, 1),
    ("1.00, 2.00 and 3.", 2, "too_few", 17, 1),
    ("1.00, 2.00 and 3.5, -", 2, "too_few", 21, 1),
    ("", 2, "too_few", 0, 0),
    ("1.00, 2.00 and 3.x", 2, "malformed", 16, 1),
    ("1.00, 2.00 3", 2, "malformed", 11, 1),
    ("1.00, 2.00 and and", 2, "malformed", 15, 1),
    ("1.00, 2.00x", 1, "malformed", 10, 1),
    ("1.00; 2.00", 1, "malformed", 4, 0),
    ("9" * 400 + ", 1", 1, "malformed", 0, 0),  # overflows a float: not a number
    ("\u0661, 2", 1, "malformed", 0, 0),  # an Arabic-Indic digit is not an ASCII digit
])
def test_decode_statuses(text, n, status, error_char, num_parsed):
    out = decode_plan(text, n)
    assert (out.status, out.error_char, out.num_parsed) == (status, error_char, num_parsed)
    assert out.xy.shape == (num_parsed, 2) and out.spans.shape == (num_parsed, 2)


def test_decode_spans():
    out = decode_plan(PLAN, 3)
    assert [PLAN[a:b] for a, b in out.spans.tolist()] == ["4.87, -0.44", "5.23, -0.53", "5.60, -0.64"]
    np.testing.assert_allclose(out.xy, [[4.87, -0.44], [5.23, -0.53], [5.60, -0.64]])


@given(st.text())
@settings(max_examples=500, deadline=None)
def test_decode_never_raises_on_any_text(text):
    out = decode_plan(text, 4)
    assert out.status in STATUSES
    assert np.all(np.isfinite(out.xy)) and out.num_parsed <= 4
    assert (out.error_char is None) == (out.status == "ok")


@given(st.text(alphabet="0123456789.,- and\n\t-"), st.integers(0, 6))
@settings(max_examples=500, deadline=None)
def test_decode_never_raises_on_plan_like_text(text, n):
    out = decode_plan(text, n)
    assert out.status in STATUSES and out.num_parsed <= n
    if out.error_char is not None:
        assert 0 <= out.error_char <= len(text)
    offsets = np.array([(i, i + 1) for i in range(len(text))]).reshape(-1, 2)
    align = align_tokens(out, offsets, n)  # one token per character: never raises either
    assert len(align.waypoint_token) == out.num_parsed


finite = st.floats(-999.0, 999.0, allow_nan=False, allow_infinity=False)


@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 40), st.just(2)), elements=finite))
@settings(max_examples=300, deadline=None)
def test_encode_then_decode_is_identity_within_tolerance(xy):
    text = encode_plan(xy)
    assert "-0.00" not in text
    out = decode_plan(text, len(xy))
    assert out.status == "ok"
    assert np.max(np.abs(out.xy - xy)) <= 0.005 + 1e-9
    assert encode_plan(out.xy) == text


def _reward_tokens(tokenizer, text: str, n: int) -> tuple[list[int], list[tuple[int, int]]]:
    enc = tokenizer.encode(text)
    return align_tokens(decode_plan(text, n), np.array(enc.offsets), n).waypoint_token.tolist(), enc.offsets


def _last_chars(text: str) -> list[int]:
    """Index of each waypoint's last character, found by hand: before each " and", and the end."""
    ands = [i for i in range(len(text)) if text.startswith(" and", i)]
    return [i - 1 for i in ands] + [len(text) - 1]


def test_reward_tokens_builtin_exact():
    tok = BuiltinTokenizer()
    tokens, offsets = _reward_tokens(tok, PLAN, 3)
    pieces = [PLAN[a:b] for a, b in offsets]
    assert pieces[:5] == ["4", ".87", ", -0", ".44", " and "]
    assert tokens == [3, 8, 13] and len(pieces) == 14
    assert [pieces[i] for i in tokens] == [".44", ".53", ".64"]
    assert all(pieces[i + 1] == " and " for i in tokens[:-1])


@pytest.mark.parametrize("pre_tokenizer", ["bytelevel", "none"])
def test_reward_tokens_hf(pre_tokenizer):
    tok = HFTokenizer(train_hf_tokenizer(pre_tokenizer))
    tokens, offsets = _reward_tokens(tok, PLAN, 3)
    for k, char in enumerate(_last_chars(PLAN)):
        a, b = offsets[tokens[k]]
        assert a <= char < b  # the token holding the waypoint's last digit ...
        if k < 2:  # ... which is the token just before " and" (or the one merging it)
            and_at = char + 1
            assert offsets[tokens[k] + 1][0] <= and_at < offsets[tokens[k] + 1][1] or and_at < b
    assert tokens[-1] == len(offsets) - 1
    if pre_tokenizer == "none":  # tokens starting with a space that hold the next waypoint's start
        assert any(PLAN[a:b].startswith(" and 5") for a, b in offsets)


def test_alignment_with_merged_digit_and_separator():
    """A tokenizer whose tokens merge a digit with " and" puts the reward on the merged token."""
    text = "1.00, 2.00 and 3.00, 4.00"
    pieces = ["1.00", ", 2.0", "0 and", " 3", ".00, 4", ".00"]
    offsets, pos = [], 0
    for p in pieces:
        offsets.append((pos, pos + len(p)))
        pos += len(p)
    assert "".join(pieces) == text
    align = align_tokens(decode_plan(text, 2), np.array(offsets), 2)
    assert align.waypoint_token.tolist() == [2, 5] and align.failure_token is None


def test_failure_tokens():
    tok = BuiltinTokenizer()
    text = "4.87, -0.44 and 5.2x, 1.00"
    enc = tok.encode(text)
    align = align_tokens(decode_plan(text, 3), np.array(enc.offsets), 3)
    a, b = enc.offsets[align.failure_token]
    assert a <= text.index("x") < b and align.waypoint_token.tolist() == [3]
    # Too few: the failure goes on the last token, EOS when it is included (an empty span at the end).
    short = "4.87, -0.44 and 5.23, -0.53"
    ids = tok.encode(short).ids + [tok.eos_id]
    decoded, offsets = tok.decode_with_offsets(ids)
    assert decoded == short and tuple(offsets[-1]) == (len(short), len(short))
    align = align_tokens(decode_plan(decoded, 3), offsets, 3)
    assert align.failure_token == len(ids) - 1 and align.waypoint_token.tolist() == [3, 8]
    # Too many: the failure is the separator after the last expected waypoint.
    enc = tok.encode(PLAN)
    align = align_tokens(decode_plan(PLAN, 2), np.array(enc.offsets), 2)
    assert align.failure_token == 9 and PLAN[slice(*enc.offsets[9])] == " and "
    assert align_tokens(decode_plan("", 2), np.zeros((0, 2)), 2).failure_token is None


def test_upsample_2hz_to_10hz():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(16, 2)) * 10
    up = upsample(xy, 2.0, 10.0)
    assert up.shape == (80, 2)
    np.testing.assert_allclose(up[4::5], xy)  # point 5k+4 is waypoint k
    np.testing.assert_allclose(up[0], xy[0] / 5)  # linear from the origin at t0
    np.testing.assert_allclose(up[6], 0.6 * xy[0] + 0.4 * xy[1])  # 0.7 s: between waypoints at 0.5 s and 1.0 s
    np.testing.assert_allclose(upsample(xy, 2.0, 2.0), xy)


def test_future_waypoints_in_ego_frame():
    scene = straight_road_scene(ego_speed=10.0, yaw=1.1, origin=(50.0, -20.0))
    cfg = TrajectoryConfig(num_waypoints=16, output_hz=2.0, sim_hz=10.0)
    xy, valid = future_waypoints(scene, cfg)
    assert valid.all()
    np.testing.assert_allclose(xy, np.stack([5.0 * np.arange(1, 17), np.zeros(16)], 1), atol=1e-4)  # float32 heading
    # 3 Hz does not divide 10 Hz: linear between the neighbouring log steps.
    xy3, _ = future_waypoints(scene, TrajectoryConfig(num_waypoints=4, output_hz=3.0, sim_hz=10.0))
    np.testing.assert_allclose(xy3[:, 0], 10.0 * np.arange(1, 5) / 3.0, atol=1e-4)
    # Past the log's end (index 90) the waypoints are invalid.
    long, ok = future_waypoints(scene, TrajectoryConfig(num_waypoints=20, output_hz=2.0, sim_hz=10.0))
    assert ok.tolist() == [True] * 16 + [False] * 4 and np.all(long[~ok] == 0)


def test_check_plausible_cuts_a_plan_at_its_first_impossible_jump():
    from magnified.inputs.codec import check_plausible

    text = "1.00, 0.00 and 2.00, 0.00 and 1500.00, 3.00 and 3.00, 0.00"
    decoded = check_plausible(decode_plan(text, 4), max_step_m=30.0)
    assert decoded.status == "implausible" and decoded.num_parsed == 2
    assert decoded.error_char == text.index("1500.00")
    assert check_plausible(decode_plan(text, 4), max_step_m=0).status == "ok", "0 turns the check off"
    first = check_plausible(decode_plan("40.00, 0.00 and 41.00, 0.00", 2), max_step_m=30.0)
    assert first.status == "implausible" and first.num_parsed == 0, "the first waypoint is measured from the ego"
    fine = decode_plan("10.00, 0.00 and 20.00, 5.00", 2)
    assert check_plausible(fine, max_step_m=30.0) is fine
