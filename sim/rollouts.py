"""Closed-loop rollouts (actor.mode = closed_loop): each scene is driven in the simulator (or, with
data.source = highway, a live highway-env episode with its reactive traffic) through the one re-plan loop, a
plan sampled at every re-plan, and every plan becomes a rollout scored on what was executed.

For the plan made at re-plan r (step t_r), executed for n_r steps until the next re-plan:
- the tokens of its waypoints driven before the next re-plan get those waypoints' costs (overlap and
  off-road of the executed ego box against the agents as simulated; with reward.progress, the route arc
  length the executed path gained);
- the rest of the drive's cost comes back as the return to go G_r = sum_{j > r} gamma_replan^(j - r) C_j,
  where C_j is segment j's summed reward, added on the token of the plan's last executed waypoint.
The plans made at t0 for the samples of one scene start from the same state, so they share a group id (the
group baseline); later re-plans are groups of one, unless actor.branching forks a group at each of them.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from magnified.config import Config, ConfigError
from magnified.io.rollout import RolloutData
from magnified.metrics.planning import PlanCosts, logged_future
from magnified.policy.base import PlanResult
from magnified.policy.planner import ModelPlanner
from magnified.rl.alternatives import executed_alternatives, integer_tokens
from magnified.rl.rewards import PATH_TERMS, Reward, WaypointCosts, plan_log_error, waypoint_costs
from magnified.rl.scoring import ScoredPlan, collect_rollouts, steps_per_waypoint, to_rollout
from magnified.types.route import with_route
from magnified.types.scene import Route, Scene
from sim import simulator
from sim.eval.closed_loop import EvalSettings, LogReplayWorld, Timing, World, call_planner, plan_to_world, replan_loop
from sim.eval.samples import sampling_planner


def closed_loop_settings(cfg: Config, seed: int) -> EvalSettings:
    """The re-plan loop an actor drives: actor.replan_every, actor.agents, eval.dynamics."""
    s = steps_per_waypoint(cfg)
    if cfg.actor.replan_every % s:
        raise ConfigError(f"actor.replan_every = {cfg.actor.replan_every} must be a multiple of the {s} steps per "
                         f"waypoint, so a re-plan falls between waypoints")
    return EvalSettings(cfg.actor.replan_every, cfg.actor.agents, cfg.eval.dynamics, simulator.HORIZON_STEPS,
                        cfg.trajectory.sim_hz, seed)


def segment_costs(costs: PlanCosts, start: int, num_waypoints: int, s: int) -> PlanCosts:
    """The executed drive's per-step costs (1, H) cut to the `num_waypoints` waypoints from step `start`."""
    sl = slice(start, start + num_waypoints * s)
    return PlanCosts(**{f.name: getattr(costs, f.name)[:, sl] for f in dataclasses.fields(PlanCosts)})


@dataclass(frozen=True)
class Drive:
    """What one drive executed, world frame: path (H + 1, 2) [m] the ego's positions at steps 0..H (step 0: the
    start), costs (1, H) at steps 1..H against the other agents as simulated, the route its progress term is
    measured along (one with under two valid points gives no progress), and the logged ego at steps 1..H, log_xy
    (H, 2) and log_valid (H,), which the imitation term measures the path against."""

    path: np.ndarray
    costs: PlanCosts
    route: Route
    dt: float
    log_xy: np.ndarray
    log_valid: np.ndarray

    @classmethod
    def of(cls, world: World, i: int, start: Scene, dt: float, log: Scene | None = None) -> Drive:
        """Drive i of `world`, whose observation at step 0 was `start`; `log` (default `start`) holds the logged
        ego future the path is measured against."""
        ego_xy, costs = world.executed(i)
        log_xy, log_valid = logged_future(start if log is None else log, len(ego_xy))
        return cls(np.concatenate([start.sdc_xy[start.current_time_index][None], ego_xy]), costs,
                   with_route(start).route, dt, log_xy, log_valid)

    def waypoint_costs(self, start: int, num_waypoints: int, s: int, reward: Reward) -> WaypointCosts:
        """The costs of `num_waypoints` waypoints of `s` steps from step `start`; the path's terms (route progress,
        jerk, infeasibility) only when `reward` uses them."""
        seg = segment_costs(self.costs, start, num_waypoints, s)
        sl = slice(start, start + num_waypoints * s)  # steps start+1.. of the path (its row 0 is step 0)
        path = self.path[1:][sl]
        err = plan_log_error(path, self.log_xy[sl], self.log_valid[sl]) if reward.uses("imitation") else None
        if not reward.uses(*PATH_TERMS):
            return waypoint_costs(seg, 0, s, log_error_10hz=err)
        return waypoint_costs(seg, 0, s, plan_10hz=path, dt=self.dt, route_xy=self.route.xy,
                              route_valid=self.route.valid, origin_xy=self.path[start], log_error_10hz=err)


def segment_reward(drive: Drive, start: int, executed: int, reward: Reward, s: int) -> float:
    """The summed waypoint reward of the drive's `executed` steps from step `start` (a segment's C_r)."""
    return float(reward.waypoint_rewards(drive.waypoint_costs(start, executed // s, s, reward)).total.sum())


def score_segment(plan: PlanResult, drive: Drive, start: int, executed: int, reward: Reward,
                  cfg: Config) -> ScoredPlan:
    """A plan's token rewards from the costs of its waypoints executed from step `start` for `executed`
    steps; terms["executed"] is their summed reward (the segment's C_r, without the parse penalty)."""
    s = steps_per_waypoint(cfg)
    num_exec = executed // s
    wc = drive.waypoint_costs(start, num_exec, s, reward)
    seg = segment_costs(drive.costs, start, num_exec, s)
    terms = reward.waypoint_rewards(wc)
    k = plan.num_parsed
    kk = min(k, num_exec)  # executed waypoints the plan wrote
    missing = cfg.trajectory.num_waypoints - k
    rewards = reward.token_rewards(terms.total[:kk], plan.alignment.waypoint_token[:kk], len(plan.tokens),
                                   plan.alignment.failure_token, missing_waypoints=missing)
    overlap, offroad = np.zeros(k, np.int32), np.zeros(k, bool)  # beyond the executed waypoints: not observed
    overlap[:kk], offroad[:kk] = wc.overlap[:kk], wc.offroad[:kk]
    summed = {name: float(v[:kk].sum()) for name, v in terms.terms.items()}
    summed["executed"] = float(terms.total[:num_exec].sum())
    if plan.alignment.failure_token is not None:
        summed["parse_failure"] = -reward.parse_failure_penalty * max(1, missing)
    return ScoredPlan(token_rewards=rewards, overlap=overlap, offroad=offroad, terms=summed, costs=seg)


def with_return_to_go(scored: ScoredPlan, plan: PlanResult, g: float, executed_waypoints: int,
                      level: str) -> ScoredPlan:
    """`scored` with g added on the token of the plan's last executed waypoint (the last token when it wrote
    none of them, or at level "sequence")."""
    kk = min(plan.num_parsed, executed_waypoints)
    rewards = scored.token_rewards.copy()
    last = int(plan.alignment.waypoint_token[kk - 1]) if kk > 0 and level == "token" else len(plan.tokens) - 1
    rewards[last] += np.float32(g)
    return dataclasses.replace(scored, token_rewards=rewards, terms={**scored.terms, "return_to_go": float(g)})


def returns_to_go(segment_rewards: list[float], gamma: float) -> list[float]:
    """G_r = sum_{j > r} gamma^(j - r) C_j for each segment r."""
    out, g = [0.0] * len(segment_rewards), 0.0
    for r in range(len(segment_rewards) - 1, -1, -1):
        out[r] = g
        g = gamma * (segment_rewards[r] + g)
    return out


def collect_closed_loop_rollouts(planner, reward: Reward, scenes: list[Scene], *, samples_per_scene: int, run: str,
                                 actor_id: str, policy_version: int, seed: int, batch_index: int = 0,
                                 cfg: Config | None = None) -> list[RolloutData]:
    """Drive `samples_per_scene` copies of each log scene in closed loop (other agents: actor.agents) with
    the planner sampling at rl.temperature; one rollout per plan (see the module docstring). cfg (default:
    the planner's) gives the loop (actor.*), the trajectory and rl.gamma_replan."""
    cfg = cfg or planner.cfg
    settings = closed_loop_settings(cfg, seed)
    world = LogReplayWorld([with_route(sc) for sc in scenes for _ in range(samples_per_scene)], settings)
    return drive_and_score(world, planner, reward, settings, cfg, samples_per_scene=samples_per_scene, run=run,
                           actor_id=actor_id, policy_version=policy_version, seed=seed, batch_index=batch_index)


def collect_highway_rollouts(planner, reward: Reward, num_episodes: int, *, samples_per_scene: int, run: str,
                             actor_id: str, policy_version: int, seed: int, batch_index: int = 0,
                             cfg: Config | None = None) -> list[RolloutData]:
    """Closed-loop rollouts on live highway-env episodes (data.highway_env), its own reactive IDM traffic
    around the ego: `num_episodes` fresh clean episodes, `samples_per_scene` live copies of each."""
    from sim.eval.highway_live import HighwayWorld, record_clean_episodes  # heavy: highway-env takes seconds to import

    cfg = cfg or planner.cfg
    settings = closed_loop_settings(cfg, seed)
    seeds, logs = record_clean_episodes(cfg.data.highway_env, num_episodes, seed * 1_000_003 + batch_index)
    world = HighwayWorld(cfg.data.highway_env, [s for s in seeds for _ in range(samples_per_scene)],
                         [log for log in logs for _ in range(samples_per_scene)], settings)
    try:
        return drive_and_score(world, planner, reward, settings, cfg, samples_per_scene=samples_per_scene, run=run,
                               actor_id=actor_id, policy_version=policy_version, seed=seed, batch_index=batch_index)
    finally:
        world.close()


def drive_and_score(world: World, planner, reward: Reward, settings: EvalSettings, cfg: Config, *,
                    samples_per_scene: int, run: str, actor_id: str, policy_version: int, seed: int,
                    batch_index: int) -> list[RolloutData]:
    """Run the re-plan loop on `world` (drive i = sample i % S of scene i // S) and make every plan a rollout."""
    seen: list[tuple[int, list[Scene], list[PlanResult]]] = []
    logs = world.observe(True, 0)  # the logged ego futures, before the drives move
    replan_loop(world, sampling_planner(planner), settings, Timing(), seed * 1_000_003 + batch_index,
                on_plan=lambda step, obs, results: seen.append((step, obs, results)))
    h, s, out = settings.horizon_steps, steps_per_waypoint(cfg), []
    spans = [(step, min(settings.replan_every, h - step)) for step, _, _ in seen]
    table = integer_tokens(planner.tokenizer) if cfg.rl.counterfactual > 0 else None
    for i in range(len(seen[0][1]) if seen else 0):
        drive = Drive.of(world, i, seen[0][1][i], 1.0 / settings.sim_hz, log=logs[i])
        boxes = None if table is None else world.agent_boxes(i)
        scored = [score_segment(results[i], drive, step, n, reward, cfg) for (_, _, results), (step, n)
                  in zip(seen, spans)]
        togo = returns_to_go([p.terms["executed"] for p in scored], cfg.rl.gamma_replan)
        episode = f"{actor_id}:{batch_index}:{i // samples_per_scene}:{i % samples_per_scene}"
        for r, ((step, obs, results), (_, n)) in enumerate(zip(seen, spans)):
            scene, plan = obs[i], results[i]
            with_g = with_return_to_go(scored[r], plan, togo[r], n // s, reward.cfg.level)
            alts = None if boxes is None else executed_alternatives(
                scene, plan, *boxes, step, n // s, reward, table, cfg.rl.counterfactual_radius, cfg.trajectory.sim_hz,
                log_xy=drive.log_xy, log_valid=drive.log_valid, axes=cfg.rl.counterfactual_axes,
                tail=cfg.rl.counterfactual_tail)
            rollout = to_rollout(scene.in_ego_frame(), plan, with_g, run=run, actor_id=actor_id,
                                 policy_version=policy_version, seed=seed,
                                 group_id=(f"{actor_id}:{batch_index}:{i // samples_per_scene}" if r == 0
                                           else f"{episode}:{r}"), alts=alts)
            out.append(dataclasses.replace(rollout, mode="closed_loop", episode_id=episode, replan_index=r,
                                           executed_xy=scene.ego_frame().to_local(drive.path[step + 1:step + 1 + n])))
    return out


# ----------------------------------------------------------------------------- branching (actor.branching)
# With actor.branching the simulator's state is forked at every re-plan point r of a drive into K =
# actor.samples_per_scene branches: their K plans are sampled from one encoding of the observation and share a
# group id (the group baseline compares them); each branch executes its plan for the segment and is continued
# to the horizon with the current policy's median plan, as VinePPO estimates a step's value with Monte Carlo
# continuations; its rollout gets its executed waypoints' costs and the continuation's cost as its return to
# go. The drive itself follows branch 0. R re-plans give K * R rollouts, as K unbranched drives do, for about
# (R + 1) / 2 times the planner rows: the continuations are what cost.


def median_planner(planner: ModelPlanner) -> ModelPlanner:
    """The same model, decoding the median plan (eval.greedy and eval.median on)."""
    cfg = dataclasses.replace(planner.cfg, eval=dataclasses.replace(planner.cfg.eval, greedy=True, median=True))
    return ModelPlanner(planner.policy, planner.tokenizer, cfg)


def collect_branched_rollouts(planner: ModelPlanner, reward: Reward, scenes: list[Scene], *, samples_per_scene: int,
                              run: str, actor_id: str, policy_version: int, seed: int, batch_index: int = 0,
                              cfg: Config | None = None, timing: Timing | None = None) -> list[RolloutData]:
    """Drive each log scene once in closed loop, forking `samples_per_scene` sampled plans at every re-plan point
    (see the branching section's note); rollouts come re-plan point by re-plan point, scene by scene, branch by branch."""
    cfg = cfg or planner.cfg
    settings = closed_loop_settings(cfg, seed)
    sampler, median = sampling_planner(planner), median_planner(planner)
    timing = timing or Timing()
    K, h, k, s = samples_per_scene, settings.horizon_steps, settings.replan_every, steps_per_waypoint(cfg)
    starts = [with_route(sc) for sc in scenes]
    spine = LogReplayWorld(starts, settings)
    base_seed = seed * 1_000_003 + batch_index
    out = []
    for r, step in enumerate(range(0, h, k)):
        n = min(k, h - step)
        obs = spine.observe(False, step)
        results = call_planner(sampler, obs, base_seed + 7919 * step, timing, samples=K)  # plan j of drive b at b*K + j
        branches = spine.fork([b for b in range(len(scenes)) for _ in range(K)])
        branches.execute([plan_to_world(res, obs[i // K], settings)[0] for i, res in enumerate(results)], n)
        spine = branches.fork(list(range(0, len(results), K)))  # the drive goes on along branch 0
        replan_loop(branches, median, settings, timing, base_seed + 104_729 * (r + 1), start=step + n)
        for i, plan in enumerate(results):
            b = i // K
            drive = Drive.of(branches, i, starts[b], 1.0 / settings.sim_hz)
            later = [segment_reward(drive, t, min(k, h - t), reward, s) for t in range(step + n, h, k)]
            g = returns_to_go([0.0, *later], cfg.rl.gamma_replan)[0]
            scored = with_return_to_go(score_segment(plan, drive, step, n, reward, cfg), plan, g, n // s,
                                       reward.cfg.level)
            scene = obs[b]
            group = f"{actor_id}:{batch_index}:{b}" + (f":r{r}" if r else "")
            rollout = to_rollout(scene.in_ego_frame(), plan, scored, run=run, actor_id=actor_id,
                                 policy_version=policy_version, seed=seed, group_id=group)
            out.append(dataclasses.replace(rollout, mode="closed_loop", episode_id=f"{actor_id}:{batch_index}:{b}",
                                           replan_index=r,
                                           executed_xy=scene.ego_frame().to_local(drive.path[step + 1:step + 1 + n])))
    return out


def rollouts_per_scene(cfg: Config) -> int:
    """Rollouts one scene gives: its samples, times the re-plans of a drive in closed loop; open loop, its median
    plan too with actor.median_plans."""
    if cfg.actor.mode != "closed_loop":
        return max(1, cfg.actor.samples_per_scene) + int(cfg.actor.median_plans)
    return max(1, cfg.actor.samples_per_scene) * -(-simulator.HORIZON_STEPS // cfg.actor.replan_every)


def collect(planner, reward: Reward, scenes: list[Scene], cfg: Config, *, run: str, actor_id: str,
            policy_version: int, seed: int, generator=None, batch_index: int = 0) -> list[RolloutData]:
    """The rollouts of cfg.actor.mode for `scenes`, cfg.actor.samples_per_scene samples each: the one entry
    the actor processes and the serial learner share. actor.median_plans is open loop's: a closed-loop drive
    executes its sampled plans, so closed loop leaves it out."""
    if cfg.actor.mode == "closed_loop" and cfg.actor.branching:
        if cfg.data.source == "highway":
            raise ConfigError("actor.branching forks the log simulator's state; a live highway-env episode can't be "
                              "forked (use actor.branching = false with data.source = highway)")
        return collect_branched_rollouts(planner, reward, scenes, samples_per_scene=cfg.actor.samples_per_scene,
                                         run=run, actor_id=actor_id, policy_version=policy_version, seed=seed,
                                         batch_index=batch_index, cfg=dataclasses.replace(planner.cfg, actor=cfg.actor))
    if cfg.actor.mode == "closed_loop" and cfg.data.source == "highway":  # live episodes, not the recordings
        return collect_highway_rollouts(planner, reward, len(scenes), samples_per_scene=cfg.actor.samples_per_scene,
                                        run=run, actor_id=actor_id, policy_version=policy_version, seed=seed,
                                        batch_index=batch_index, cfg=dataclasses.replace(planner.cfg, actor=cfg.actor))
    if cfg.actor.mode == "closed_loop":
        return collect_closed_loop_rollouts(planner, reward, scenes, samples_per_scene=cfg.actor.samples_per_scene,
                                            run=run, actor_id=actor_id, policy_version=policy_version, seed=seed,
                                            batch_index=batch_index, cfg=dataclasses.replace(planner.cfg,
                                                                                             actor=cfg.actor))
    return collect_rollouts(planner, reward, scenes, samples_per_scene=cfg.actor.samples_per_scene, run=run,
                            actor_id=actor_id, policy_version=policy_version, seed=seed, generator=generator,
                            batch_index=batch_index, median_plans=cfg.actor.median_plans)
