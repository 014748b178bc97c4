"""Counterfactual integer tokens: what each other value of a waypoint's integer part would have cost.

A waypoint "12.34, -3.21" is written as the tokens 12 .34 , -3 .21; the integer tokens (12 and , -3) pick
the waypoint to the metre. For each of them the actor scores every other integer token whose value lies
within `radius` metres of the sampled one, keeping the fraction and the rest of the plan: the ego box is
put there at the waypoint's own time step, with the sampled plan's heading, against the logged agents and
the road edges. The reward change of each alternative lets the learner take the expected gradient over that
token's values in closed form (rl.counterfactual) instead of one sampled action's.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from magnified.metrics.planning import PlanCosts, road_edge_index, scene_agents, score_plans_against
from magnified.policy.base import PlanResult
from magnified.rl.rewards import Reward
from magnified.types.scene import Scene

_INTEGER = re.compile(r"(, )?(-?)([0-9]{1,2})")


@dataclass(frozen=True)
class Alternatives:
    """Flat alternatives of one plan: output position (M,) int32, token id (M,) int32 and the plan's reward
    change (M,) float32 had that token been written there instead (the sampled token itself: 0)."""

    positions: np.ndarray
    token_ids: np.ndarray
    reward_deltas: np.ndarray

    @classmethod
    def empty(cls) -> "Alternatives":
        return cls(np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.float32))


class IntegerTokens:
    """The tokenizer's integer-part tokens: id -> (comma, negative, magnitude), and back.

    "12" and "-0" are x parts, ", 3" and ", -0" y parts ("-0.5" is -0.5: the sign belongs to the integer token)."""

    def __init__(self, tokenizer) -> None:
        self.of_id: dict[int, tuple[bool, bool, int]] = {}
        for i in range(tokenizer.vocab_size):
            m = _INTEGER.fullmatch(tokenizer.decode([i]))
            if m:
                self.of_id[i] = (bool(m.group(1)), bool(m.group(2)), int(m.group(3)))
        self.id_of = {v: k for k, v in self.of_id.items()}

    def candidates(self, token: int, value: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Token ids (C,) of the same kind as `token` whose value, with `value`'s fraction kept, lies within
        `radius` [m] of `value`, and those values (C,) [m]."""
        comma, negative, magnitude = self.of_id[token]
        fraction = abs(value) - magnitude  # [0, 1)
        ids, values = [], []
        for neg in (False, True):
            for k in range(max(0, int(abs(value) - radius) - 1), int(abs(value) + radius) + 2):
                v = -(k + fraction) if neg else k + fraction
                tid = self.id_of.get((comma, neg, k))
                if tid is not None and abs(v - value) <= radius + 1e-6:
                    ids.append(tid)
                    values.append(v)
        return np.asarray(ids, np.int64), np.asarray(values, np.float64)


def integer_positions(tokens: np.ndarray, ends: np.ndarray, table: IntegerTokens) -> np.ndarray:
    """(K, 2) int64: the output positions of waypoint k's x and y integer tokens, -1 where its span (end[k-1],
    end[k]] does not hold exactly one plain and one comma integer token, in that order."""
    out = np.full((len(ends), 2), -1, np.int64)
    start = 0
    for k, end in enumerate(np.asarray(ends, np.int64)):
        found = [t for t in range(start, int(end) + 1) if int(tokens[t]) in table.of_id]
        if len(found) == 2 and not table.of_id[int(tokens[found[0]])][0] and table.of_id[int(tokens[found[1]])][0]:
            out[k] = found
        start = int(end) + 1
    return out


def point_rewards(reward: Reward, overlap: np.ndarray, offroad: np.ndarray) -> np.ndarray:
    """The overlap and off-road terms of the reward at single steps: -w_overlap c - w_offroad I, any shape."""
    return -(reward.weights.get("overlap", 0.0) * overlap + reward.weights.get("offroad", 0.0) * offroad)


def alternatives(scene: Scene, plan: PlanResult, costs: PlanCosts, reward: Reward, table: IntegerTokens,
                 steps_per_waypoint: int, radius: float) -> Alternatives:
    """The counterfactual integer tokens of a sampled plan in `scene` (its SDC's ego frame at t0); `costs`
    is the plan's own 10 Hz PlanCosts (its headings are reused)."""
    k = plan.num_parsed
    if k == 0 or plan.tokens is None or plan.alignment is None or radius <= 0:
        return Alternatives.empty()
    s = steps_per_waypoint
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token[:k], table)  # (K, 2)
    rows = []  # (waypoint, coordinate, position, token ids (C,), values (C,))
    for w in range(k):
        for d in range(2):
            if where[w, d] >= 0:
                ids, values = table.candidates(int(plan.tokens[where[w, d]]), float(plan.xy[w, d]), radius)
                rows.append((w, d, int(where[w, d]), ids, values))
    if not rows:
        return Alternatives.empty()
    c = max(len(r[3]) for r in rows)
    xy = np.repeat(np.asarray(plan.xy[:k], np.float64)[None], 2 * c + 1, 0)  # (2C + 1, K, 2): row 2C the plan
    ok = np.zeros((2 * c + 1, k), bool)
    ok[-1] = True
    for w, d, _, ids, values in rows:
        xy[d * c:d * c + len(values), w, d] = values
        ok[d * c:d * c + len(values), w] = True
    steps = (np.arange(k) + 1) * s - 1  # each waypoint's own 10 Hz step
    corners, valid = scene_agents(scene, k * s)
    heading = np.repeat(costs.heading[:1, steps], 2 * c + 1, 0)  # (2C + 1, K) the sampled plan's headings
    tr, t0, sdc = scene.tracks, scene.current_time_index, scene.sdc_index
    scored = score_plans_against(xy, heading, (float(tr.length[sdc, t0]), float(tr.width[sdc, t0])),
                                 corners[:, steps], valid[:, steps], road_edge_index(scene.roadgraph), ok)
    r = point_rewards(reward, scored.overlap, scored.offroad & scored.offroad_valid)  # (2C + 1, K)
    delta = r - r[-1:]
    positions, token_ids, deltas = [], [], []
    for w, d, pos, ids, values in rows:
        positions.append(np.full(len(ids), pos))
        token_ids.append(ids)
        deltas.append(delta[d * c:d * c + len(ids), w])
    return Alternatives(np.concatenate(positions).astype(np.int32), np.concatenate(token_ids).astype(np.int32),
                        np.concatenate(deltas).astype(np.float32))
