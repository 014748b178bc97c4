"""Score a sampled plan against its scene: per-waypoint costs, token-level rewards, the Rollout record."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from magnified.config import Config, ConfigError
from magnified.metrics.planning import PlanCosts, logged_future, score_plans
from magnified.policy.base import PlanResult
from magnified.rl.alternatives import Alternatives, alternatives, integer_tokens
from magnified.rl.rewards import PATH_TERMS, Reward, plan_log_error, waypoint_costs
from magnified.io.rollout import RolloutData
from magnified.types.scene import Scene
from magnified.inputs.codec import upsample
from magnified.types.route import with_route


@dataclass(frozen=True)
class ScoredPlan:
    """One plan's RL signal.

    token_rewards (L,) float32, one per output token (EOS included)
    overlap (K,) int32 c_t and offroad (K,) bool I_t at the K parsed waypoints
    terms {name: summed reward of that term}; costs: the 10 Hz PlanCosts (1, T)
    """

    token_rewards: np.ndarray
    overlap: np.ndarray
    offroad: np.ndarray
    terms: dict[str, float]
    costs: PlanCosts


def steps_per_waypoint(cfg: Config) -> int:
    s = cfg.trajectory.sim_hz / cfg.trajectory.output_hz
    if abs(s - round(s)) > 1e-9:
        raise ValueError(f"sim_hz {cfg.trajectory.sim_hz} is not a multiple of output_hz {cfg.trajectory.output_hz}")
    return int(round(s))


def score_plan(scene: Scene, plan: PlanResult, cfg: Config, reward: Reward) -> ScoredPlan:
    """Costs and token rewards of `plan` in `scene`, which must be in the SDC's ego frame at t0."""
    s = steps_per_waypoint(cfg)
    xy10 = upsample(plan.xy, cfg.trajectory.output_hz, cfg.trajectory.sim_hz)  # (T, 2)
    valid10 = np.arange(len(xy10)) < plan.num_parsed * s  # (T,) only parsed waypoints are scored
    costs = score_plans(scene, xy10[None], plan_valid=valid10[None])
    route = scene.route if reward.uses("progress") else None  # in the scene's (ego) frame
    log_error = plan_log_error(xy10, *logged_future(scene, len(xy10)), valid10) if reward.uses("imitation") else None
    wc = waypoint_costs(costs, 0, s, plan_10hz=xy10 if reward.uses(*PATH_TERMS) else None,
                        route_xy=None if route is None else route.xy, route_valid=None if route is None else route.valid,
                        log_error_10hz=log_error)
    terms = reward.waypoint_rewards(wc)
    k = plan.num_parsed
    missing = cfg.trajectory.num_waypoints - k
    rewards = reward.token_rewards(terms.total[:k], plan.alignment.waypoint_token[:k], len(plan.tokens),
                                   plan.alignment.failure_token, missing_waypoints=missing)
    summed = {name: float(v[:k].sum()) for name, v in terms.terms.items()}
    if plan.alignment.failure_token is not None:
        summed["parse_failure"] = -reward.parse_failure_penalty * max(1, missing)
    return ScoredPlan(token_rewards=rewards, overlap=wc.overlap[:k], offroad=wc.offroad[:k], terms=summed,
                      costs=costs)


def boxes_at_t0(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Ego box (5,) and the other valid agents' boxes (A, 5) at t0: x, y, length, width, heading."""
    t0, tr = scene.current_time_index, scene.tracks
    rows = np.stack([tr.x[:, t0], tr.y[:, t0], tr.length[:, t0], tr.width[:, t0], tr.heading[:, t0]], -1)
    others = tr.valid[:, t0] & (np.arange(tr.num_objects) != scene.sdc_index)
    return rows[scene.sdc_index].astype(np.float32), rows[others].astype(np.float32)


def to_rollout(scene: Scene, plan: PlanResult, scored: ScoredPlan, *, run: str, actor_id: str,
               policy_version: int, seed: int, group_id: str = "", alts: Alternatives | None = None) -> RolloutData:
    """The self-contained Rollout record of one scored plan (scene in the ego frame at t0), with its
    counterfactual integer tokens when given."""
    ego, agents = boxes_at_t0(scene)
    k = plan.num_parsed
    ends = np.asarray(plan.alignment.waypoint_token[:k], np.int64)
    if ends.size and (np.any(np.diff(ends) <= 0) or ends.max() >= len(plan.tokens) or ends.min() < 0):
        ends = np.zeros(0, np.int64)  # no usable spans: the group baseline falls back to whole plans
    return RolloutData(
        run=run, actor_id=actor_id, policy_version=int(policy_version), scene_id=scene.scenario_id,
        time_index=scene.current_time_index, seed=int(seed), raster=plan.raster, prompt_ids=plan.prompt_ids,
        output_ids=plan.tokens, sample_logprobs=plan.logprobs, token_rewards=scored.token_rewards,
        waypoints=plan.xy[:k], overlap_counts=scored.overlap, offroad=scored.offroad, parse_ok=plan.parse_ok,
        parse_status=plan.decoded.status, ego_box=ego, agent_boxes=agents, reward_terms=scored.terms,
        group_id=group_id, waypoint_token_ends=ends,
        **({} if alts is None else dict(alt_positions=alts.positions, alt_token_ids=alts.token_ids,
                                         alt_reward_deltas=alts.reward_deltas)),
    )


def without_imitation(reward: Reward) -> Reward:
    """The same reward with its imitation term off (actor.median_imitation = false prices median plans by it)."""
    return Reward(dataclasses.replace(reward.cfg, imitation=0.0))


def collect_rollouts(planner, reward: Reward, scenes: list[Scene], *, samples_per_scene: int, run: str,
                     actor_id: str, policy_version: int, seed: int, generator=None,
                     batch_index: int = 0, median_plans: bool = False) -> list[RolloutData]:
    """Sample `samples_per_scene` plans per scene with the planner's sampling temperature and score them.

    The one sampling-and-scoring path, shared by the actor processes and the learner's serial mode.
    Scenes may be in any frame; each is moved to its SDC's ego frame at t0 first. The plans of one scene
    share the group id "<actor_id>:<batch_index>:<scene's position>" (the caller counts its batches).
    With rl.counterfactual > 0 each rollout carries its counterfactual integer tokens (magnified.rl.alternatives).
    With `median_plans`, each scene's median plan (the one evaluation scores) follows its samples, decoding
    "median" and its scene's group id: it trains through its alternatives only (RLBatch.sampled).
    """
    cfg = planner.cfg
    if median_plans and cfg.rl.counterfactual <= 0:
        raise ConfigError("actor.median_plans trains the median plan through its counterfactual alternatives: "
                          "set rl.counterfactual > 0")
    scenes = [with_route(s).in_ego_frame() for s in scenes]
    plans = planner.plan(scenes, greedy=False, temperature=cfg.rl.temperature, generator=generator,
                         samples=samples_per_scene)  # each scene encoded once for its group
    rows = [(i // samples_per_scene, p, "") for i, p in enumerate(plans)]
    if median_plans:  # each after its scene's samples, so a cut at a scene's end keeps both
        medians = planner.plan(scenes, greedy=True)
        rows = [row for j, p in enumerate(medians)
                for row in rows[j * samples_per_scene:(j + 1) * samples_per_scene] + [(j, p, "median")]]
    table = integer_tokens(planner.tokenizer) if cfg.rl.counterfactual > 0 else None
    pricing = {"": reward, "median": reward if cfg.actor.median_imitation else without_imitation(reward)}
    out = []
    for j, p, decoding in rows:
        s = scenes[j]
        scored = score_plan(s, p, cfg, reward)
        alts = None if table is None else alternatives(s, p, pricing[decoding], table, cfg.rl.counterfactual_radius,
                                                       cfg.trajectory.sim_hz, cfg.rl.counterfactual_axes,
                                                       cfg.rl.counterfactual_tail)
        out.append(dataclasses.replace(
            to_rollout(s, p, scored, run=run, actor_id=actor_id, policy_version=policy_version, seed=seed,
                       group_id=f"{actor_id}:{batch_index}:{j}", alts=alts), decoding=decoding))
    return out
