"""Counterfactual integer tokens: what each other value of a waypoint's integer part would have cost.

A waypoint "12.34, -3.21" is written as the tokens 12 .34 , -3 .21; the integer tokens (12 and , -3) pick
the waypoint to the metre. For each of them the actor scores every other integer token whose value lies
within `radius` metres of the sampled one, keeping the fraction and the rest of the plan: the ego box is
put there at the waypoint's own time step, with the sampled plan's heading, against the logged agents and
the road edges (and, with reward.imitation, against the logged ego at that step). The reward change of each
alternative lets the learner take the expected gradient over that token's values in closed form
(rl.counterfactual) instead of one sampled action's.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from magnified.inputs.codec import upsample
from magnified.metrics.geometry import plan_headings
from magnified.metrics.planning import logged_future, road_edge_index, scene_agents, score_plans_against
from magnified.policy.base import PlanResult
from magnified.rl.rewards import Reward
from magnified.types.frame import Frame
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


def integer_tokens(tokenizer) -> IntegerTokens:
    """The tokenizer's IntegerTokens, built once (a vocabulary scan) and kept on the tokenizer."""
    table = tokenizer.__dict__.get("_integer_tokens")
    if table is None:
        table = tokenizer.__dict__["_integer_tokens"] = IntegerTokens(tokenizer)
    return table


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


def alternatives_against(plan: PlanResult, num_waypoints: int, ego_size: tuple[float, float], agent_corners: np.ndarray,
                         agent_valid: np.ndarray, edges, reward: Reward, table: IntegerTokens, radius: float,
                         hz: float = 10.0, frame: Frame = Frame(), log_xy: np.ndarray | None = None,
                         log_valid: np.ndarray | None = None, axes: str = "xy", tail: bool = False) -> Alternatives:
    """The counterfactual integer tokens of the plan's first `num_waypoints` waypoints, each alternative placed at
    its waypoint's own step against the other agents' boxes there: agent_corners (A, N, 4, 2) and agent_valid
    (A, N), N = num_waypoints, and the road edges (EdgeIndex or None), all in the coordinates where the plan's
    frame (its ego at t0, heading +x) is `frame`. The ego box takes the sampled plan's tangent heading. With the
    logged ego at those steps, log_xy (N, 2) and log_valid (N,) in the same coordinates, the imitation term is
    priced too. axes = "y" prices only the y integer tokens: lateral moves in the plan's frame, at the plan's
    own speed along x. tail = True moves the waypoints after the alternative's by the same offset, as a plan
    written on from there would, and prices them too: its reward change is the change of the return to go from
    that waypoint (tail = False: its own waypoint's alone)."""
    k = min(num_waypoints, plan.num_parsed)
    if k <= 0 or plan.tokens is None or plan.alignment is None or radius <= 0:
        return Alternatives.empty()
    where = integer_positions(plan.tokens, plan.alignment.waypoint_token[:k], table)  # (K, 2)
    rows = []  # (waypoint, coordinate, position, token ids (C,), values (C,))
    for w in range(k):
        for d in range(2):
            if where[w, d] >= 0 and "xy"[d] in axes:
                ids, values = table.candidates(int(plan.tokens[where[w, d]]), float(plan.xy[w, d]), radius)
                rows.append((w, d, int(where[w, d]), ids, values))
    if not rows:
        return Alternatives.empty()
    base = np.asarray(plan.xy[:k], np.float64)  # (K, 2)
    first = np.cumsum([0] + [len(r[3]) for r in rows])  # tail: each waypoint-axis's first row
    if tail:  # one row per alternative, moving its waypoint and every later one: (M + 1, K, 2), the plan last
        xy = np.repeat(base[None], first[-1] + 1, 0)
        ok = np.zeros((first[-1] + 1, k), bool)
        for (w, d, _, ids, values), i in zip(rows, first):
            xy[i:i + len(values), w:, d] += (values - base[w, d])[:, None]
            ok[i:i + len(values), w:] = True
    else:  # one row per candidate rank and axis, holding that rank's move at every waypoint: (2C + 1, K, 2)
        c = max(len(r[3]) for r in rows)
        xy = np.repeat(base[None], 2 * c + 1, 0)
        ok = np.zeros((2 * c + 1, k), bool)
        for w, d, _, ids, values in rows:
            xy[d * c:d * c + len(values), w, d] = values
            ok[d * c:d * c + len(values), w] = True
    ok[-1] = True
    s = int(round(hz / plan.hz))
    steps = (np.arange(k) + 1) * s - 1  # each waypoint's own step
    heading = plan_headings(upsample(np.asarray(plan.xy, np.float64), plan.hz, hz)[None], 0.0)[0, steps]  # (K,)
    world = frame.to_world(xy)
    scored = score_plans_against(world, np.repeat(heading[None] + frame.yaw, len(xy), 0), ego_size,
                                 agent_corners[:, :k], agent_valid[:, :k], edges, ok)
    r = reward.step_rewards(scored)  # (rows, K)
    if log_xy is not None and reward.uses("imitation"):
        r = r + reward.imitation_rewards(world, log_xy[:k], log_valid[:k])
    delta = np.where(ok, r - r[-1:], 0.0)  # (rows, K)
    positions, token_ids, deltas = [], [], []
    for j, (w, d, pos, ids, values) in enumerate(rows):
        positions.append(np.full(len(ids), pos))
        token_ids.append(ids)
        deltas.append(delta[first[j]:first[j + 1]].sum(1) if tail else delta[d * c:d * c + len(ids), w])
    return Alternatives(np.concatenate(positions).astype(np.int32), np.concatenate(token_ids).astype(np.int32),
                        np.concatenate(deltas).astype(np.float32))


def sdc_size(scene: Scene) -> tuple[float, float]:
    """The SDC's logged length and width at the current time [m]."""
    tr, t0, sdc = scene.tracks, scene.current_time_index, scene.sdc_index
    return float(tr.length[sdc, t0]), float(tr.width[sdc, t0])


def alternatives(scene: Scene, plan: PlanResult, reward: Reward, table: IntegerTokens, radius: float,
                 sim_hz: float = 10.0, axes: str = "xy", tail: bool = False) -> Alternatives:
    """Open loop: the counterfactual integer tokens of a plan in `scene` (its SDC's ego frame at t0), against
    the logged agents."""
    k = plan.num_parsed
    s = int(round(sim_hz / plan.hz))
    corners, valid = scene_agents(scene, max(k, 1) * s)
    steps = (np.arange(k) + 1) * s - 1
    log_xy, log_valid = logged_future(scene, max(k, 1) * s)
    return alternatives_against(plan, k, sdc_size(scene), corners[:, steps], valid[:, steps],
                                road_edge_index(scene.roadgraph), reward, table, radius, sim_hz,
                                log_xy=log_xy[steps], log_valid=log_valid[steps], axes=axes, tail=tail)


def executed_alternatives(scene: Scene, plan: PlanResult, agent_corners: np.ndarray, agent_valid: np.ndarray,
                          start: int, num_waypoints: int, reward: Reward, table: IntegerTokens, radius: float,
                          sim_hz: float = 10.0, log_xy: np.ndarray | None = None,
                          log_valid: np.ndarray | None = None, axes: str = "xy", tail: bool = False) -> Alternatives:
    """Closed loop: the counterfactual integer tokens of the `num_waypoints` waypoints a plan made at drive step
    `start` had executed, against the other agents as they were simulated: agent_corners (A, S, 4, 2) and
    agent_valid (A, S) at the drive's steps 1..S in the world frame of `scene`, the observation the plan was made
    from (its SDC at the re-plan point is the plan's origin); log_xy (S, 2) and log_valid (S,), the logged ego at
    the same steps, price the imitation term."""
    s = int(round(sim_hz / plan.hz))
    steps = start + (np.arange(num_waypoints) + 1) * s - 1
    inside = steps[steps < agent_corners.shape[1]]
    log = {} if log_xy is None else dict(log_xy=np.asarray(log_xy)[inside], log_valid=np.asarray(log_valid)[inside])
    return alternatives_against(plan, len(inside), sdc_size(scene), agent_corners[:, inside], agent_valid[:, inside],
                                road_edge_index(scene.roadgraph), reward, table, radius, sim_hz, scene.ego_frame(),
                                axes=axes, tail=tail, **log)
