"""Counterfactual integer tokens: the table of integer pieces, their positions in a plan, and what moving a
waypoint's integer part would have cost on a fixture road."""
from __future__ import annotations

import numpy as np
import pytest

from magnified.config import Config, RewardConfig
from magnified.inputs.codec import align_tokens, decode_plan, encode_plan
from magnified.inputs.tokenizer import BuiltinTokenizer
from magnified.metrics.planning import score_plans
from magnified.policy.base import PlanResult
from magnified.rl.alternatives import IntegerTokens, alternatives, integer_positions
from magnified.rl.rewards import Reward
from magnified.inputs.codec import upsample
from tests.fixtures import AgentSpec, straight_road_scene

TOK = BuiltinTokenizer()
TABLE = IntegerTokens(TOK)


def text_plan(xy: np.ndarray) -> PlanResult:
    """The PlanResult of a plan written as text and tokenized by the built-in tokenizer (EOS at the end)."""
    text = encode_plan(xy)
    enc = TOK.encode(text)
    offsets = np.concatenate([np.asarray(enc.offsets, np.int64), [[len(text), len(text)]]])
    decoded = decode_plan(text, len(xy))
    return PlanResult(xy=decoded.xy, hz=2.0, num_parsed=len(xy), parse_ok=True, decoded=decoded,
                      alignment=align_tokens(decoded, offsets, len(xy)), text=text,
                      tokens=np.asarray(enc.ids + [TOK.eos_id], np.int64))


def test_the_table_knows_plain_and_comma_integers_and_their_signs():
    assert TABLE.of_id[TOK.encode("12").ids[0]] == (False, False, 12)
    assert TABLE.of_id[TOK.encode(", -3").ids[0]] == (True, True, 3)
    assert TABLE.of_id[TOK.encode("-0").ids[0]] == (False, True, 0)
    assert TOK.encode(".5").ids[0] not in TABLE.of_id
    ids, values = TABLE.candidates(TOK.encode("-0").ids[0], -0.5, 1.0)  # "-0" ".5"
    assert sorted(values.tolist()) == [-1.5, -0.5, 0.5]  # -1.5, -0.5 and "0" ".5"
    assert [TOK.decode([i]) for i in ids[np.argsort(values)]] == ["-1", "-0", "0"]
    ids, values = TABLE.candidates(TOK.encode(", 2").ids[0], 2.25, 2.0)
    assert sorted(values.tolist()) == [0.25, 1.25, 2.25, 3.25, 4.25]
    assert all(TOK.decode([i]).startswith(", ") for i in ids)


def test_integer_positions_find_each_waypoints_x_and_y():
    plan = text_plan(np.array([[5.25, -0.5], [10.5, 1.0], [15.75, 3.25]]))
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token, TABLE)
    assert [[TOK.decode([plan.tokens[i]]) for i in row] for row in where] == [
        ["5", ", -0"], ["10", ", 1"], ["15", ", 3"]]


def test_alternatives_price_moving_a_waypoint_into_a_car_or_off_the_road():
    # ego in lane 0 (y = 0) at 10 m/s; a car parked in lane 1 (y = 3.7) beside waypoint 4 (x = 20); the road edge
    # at y = -1.85, so an ego box (2 m wide) centred below y = -0.85 is off-road.
    scene = straight_road_scene(agents=(AgentSpec(x=20.0, y=3.7, length=4.5, width=2.0),)).in_ego_frame()
    xy = np.column_stack([5.0 * np.arange(1, 9), np.full(8, 0.25)])
    plan = text_plan(xy)
    cfg = Config()
    costs = score_plans(scene, upsample(plan.xy, 2.0, 10.0)[None])
    assert costs.overlap.sum() == 0 and not costs.offroad.any()
    reward = Reward(cfg.reward)
    alts = alternatives(scene, plan, reward, TABLE, 4.0)
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token, TABLE)
    for pos in np.unique(alts.positions):  # the sampled token is one alternative, at no change
        sel = alts.positions == pos
        assert alts.reward_deltas[sel][alts.token_ids[sel] == plan.tokens[pos]].tolist() == [0.0]

    def delta(w, d, value):
        sel = alts.positions == where[w, d]
        ids, values = TABLE.candidates(int(plan.tokens[where[w, d]]), float(plan.xy[w, d]), 4.0)
        tid = ids[np.isclose(values, value)][0]
        return float(alts.reward_deltas[sel][alts.token_ids[sel] == tid][0])

    w_o = cfg.reward.w_o
    assert delta(3, 1, 3.25) == -(1 - w_o)  # beside the parked car: an overlap
    assert delta(0, 1, 3.25) == 0.0  # far behind it: free
    assert delta(0, 1, -1.25) == -w_o and delta(6, 1, -2.25) == -w_o  # over the edge
    assert delta(0, 1, -0.25) == 0.0  # the sign flips the fraction: -0.25 is still on the road
    assert delta(3, 0, 21.0) == 0.0  # along the lane
    none = alternatives(scene, plan, Reward(RewardConfig(scale=0.0)), TABLE, 4.0)
    assert len(none.positions) == len(alts.positions) and not none.reward_deltas.any()


def test_lateral_alternatives_keep_only_the_y_tokens_and_their_prices():
    scene = straight_road_scene(agents=(AgentSpec(x=20.0, y=3.7, length=4.5, width=2.0),)).in_ego_frame()
    plan = text_plan(np.column_stack([5.0 * np.arange(1, 9), np.full(8, 0.25)]))
    both = alternatives(scene, plan, Reward(), TABLE, 4.0)
    lateral = alternatives(scene, plan, Reward(), TABLE, 4.0, axes="y")
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token, TABLE)
    assert set(np.unique(lateral.positions)) == set(where[:, 1].tolist())
    assert not set(lateral.positions.tolist()) & set(where[:, 0].tolist())
    keep = np.isin(both.positions, where[:, 1])
    for name in ("positions", "token_ids", "reward_deltas"):
        assert np.array_equal(getattr(lateral, name), getattr(both, name)[keep])


def test_tail_alternatives_move_the_later_waypoints_and_price_their_return_to_go():
    # the fixture above: a car parked beside waypoint 3 (x = 20, y = 3.7), the road edge at y = -1.85
    scene = straight_road_scene(agents=(AgentSpec(x=20.0, y=3.7, length=4.5, width=2.0),)).in_ego_frame()
    plan = text_plan(np.column_stack([5.0 * np.arange(1, 9), np.full(8, 0.25)]))
    cfg = Config()
    own = alternatives(scene, plan, Reward(cfg.reward), TABLE, 4.0)
    tail = alternatives(scene, plan, Reward(cfg.reward), TABLE, 4.0, tail=True)
    assert np.array_equal(own.positions, tail.positions) and np.array_equal(own.token_ids, tail.token_ids)
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token, TABLE)

    def delta(alts, w, d, value):
        ids, values = TABLE.candidates(int(plan.tokens[where[w, d]]), float(plan.xy[w, d]), 4.0)
        sel = (alts.positions == where[w, d]) & (alts.token_ids == ids[np.isclose(values, value)][0])
        return float(alts.reward_deltas[sel][0])

    w_o = cfg.reward.w_o
    # waypoint 0 moved into the next lane: free on its own, but the rest of the plan, moved with it, meets the car
    assert delta(own, 0, 1, 3.25) == 0.0 and delta(tail, 0, 1, 3.25) == -(1 - w_o)
    # over the edge at waypoint 2: its own cost once, or every waypoint from there on (2..7)
    assert delta(own, 2, 1, -1.25) == -w_o and delta(tail, 2, 1, -1.25) == pytest.approx(-6 * w_o)
    # the last waypoint has no later ones: both prices agree
    assert np.allclose(*(a.reward_deltas[a.positions == where[7, 1]] for a in (own, tail)))
    assert np.all(tail.reward_deltas[tail.token_ids == plan.tokens[tail.positions]] == 0.0)  # the sampled tokens


def test_near_miss_terms_price_alternatives_that_stay_on_the_road():
    # the road edge at y = -1.85 and a 2 m wide ego: a box centred at y has 0.85 + y m of clearance to it
    scene = straight_road_scene().in_ego_frame()
    plan = text_plan(np.column_stack([5.0 * np.arange(1, 9), np.full(8, 0.25)]))
    reward = Reward(RewardConfig(near_edge=0.5, near_m=1.0))
    alts = alternatives(scene, plan, reward, TABLE, 4.0)
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token, TABLE)
    sel = alts.positions == where[2, 1]  # waypoint 2: the box heads along the road there
    ids, values = TABLE.candidates(int(plan.tokens[where[2, 1]]), 0.25, 4.0)
    deltas = [alts.reward_deltas[sel][alts.token_ids[sel] == t][0] for t in ids]
    by_value = dict(zip(np.round(values, 2).tolist(), deltas))
    assert by_value[-0.25] == pytest.approx(-0.5 * 0.4)  # 0.6 m from the edge, still on the road
    assert by_value[-1.25] == pytest.approx(-0.5 - 0.5 * 1.0)  # over it: off-road (w_o = 0.5) and a full near miss
    assert by_value[1.25] == 0.0  # farther from the edge than the margin, as the plan is


def test_no_alternatives_without_a_radius():
    scene = straight_road_scene().in_ego_frame()
    plan = text_plan(np.column_stack([5.0 * np.arange(1, 9), np.zeros(8)]))
    assert alternatives(scene, plan, Reward(), TABLE, 0.0).positions.shape == (0,)


def test_the_table_is_built_once_per_tokenizer():
    from magnified.rl.alternatives import integer_tokens

    tok = BuiltinTokenizer()
    assert integer_tokens(tok) is integer_tokens(tok) and integer_tokens(tok).of_id == TABLE.of_id


def test_the_imitation_term_prices_alternatives_against_the_logged_ego():
    # the log drives along y = 0 at 10 m/s: waypoint w's logged position is (5 (w + 1), 0)
    scene = straight_road_scene(ego_speed=10.0).in_ego_frame()
    plan = text_plan(np.column_stack([5.0 * np.arange(1, 9), np.full(8, 0.25)]))
    alts = alternatives(scene, plan, Reward(RewardConfig(safety=0.0, imitation=1.0, imitation_m=4.0)), TABLE, 4.0)
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token, TABLE)

    def by_value(w, d):
        sel = alts.positions == where[w, d]
        ids, values = TABLE.candidates(int(plan.tokens[where[w, d]]), float(plan.xy[w, d]), 4.0)
        return {round(v, 2): alts.reward_deltas[sel][alts.token_ids[sel] == t][0] for t, v in zip(ids, values)}

    y, x = by_value(1, 1), by_value(3, 0)
    assert y[-0.25] == pytest.approx(0.0, abs=1e-7)  # as far from the log as the plan, on the other side
    assert y[-1.25] == pytest.approx(-(1.25 - 0.25) / 4.0) and y[2.25] == pytest.approx(-(2.25 - 0.25) / 4.0)
    assert x[23.0] == pytest.approx(-(np.hypot(3.0, 0.25) - 0.25) / 4.0, rel=1e-5)
    assert x[24.0] == pytest.approx(-(1.0 - 0.25 / 4.0), rel=1e-5)  # past imitation_m: the cost is clipped at 1
    assert x[20.0] == 0.0 and not alternatives(scene, plan, Reward(RewardConfig(safety=0.0)), TABLE,
                                               4.0).reward_deltas.any()
