"""Gymnasium env `magnified/LogReplay-v0`: drive a log scene by 8 s plans, rewarded -overlap and -off-road."""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from magnified.config import Config, load_config
from magnified.inputs.raster import render as render_raster
from magnified.metrics.planning import logged_future, road_edge_index, score_plans_against
from magnified.policy.base import PlanResult
from magnified.rl.rewards import Reward, WaypointCosts, plan_log_error, waypoint_costs
from magnified.types.route import sample_route
from magnified.types.scene import Scene
from sim import simulator
from sim.eval.closed_loop import EvalSettings, LogReplayWorld, plan_to_world
from sim.eval.results import executed_boxes
from sim.eval.video import draw_frame
from sim.scenes.womd import SceneDataset

ENV_ID = "magnified/LogReplay-v0"
MAX_AGENTS = 32  # agent rows in the observation (nearest first)
PLAN_BOUND_M = 250.0  # [m] action box: waypoints within this of the ego
STATE_BOUND = 1e4  # bound of the raw state arrays [m, m/s, rad]


class LogReplayEnv(gym.Env):
    """One log scene per episode, simulated at 10 Hz from its current time for 8 s.

    Observation (Dict), in the SDC's frame at the current step:
      raster        (H, W, 3) uint8, magnified.inputs.raster of the simulated past
      ego           (4,) float32 [speed m/s, vx m/s, vy m/s, length m]
      agents        (MAX_AGENTS, 6) float32 [x, y, heading, vx, vy, length] of the nearest valid agents
      agents_valid  (MAX_AGENTS,) int8, 1 where a row holds an agent
      route         (R, 2) float32 [m] route points (prompt.num_route_points at prompt.route_interval)
      route_valid   (R,) int8
    Action: (N, 2) float32 waypoints [m] in that frame at trajectory.output_hz (the model's 8 s plan).
    Each step executes the first `replan_every` 10 Hz steps of the plan through the ego dynamics, as the
    evaluator's re-plan loop does (sim.eval.closed_loop.LogReplayWorld). The reward is
    magnified.rl.rewards.Reward of the config's reward section summed over those steps: by default
    r_t = -(1 - w_o) c_t - w_o I_t (c_t overlapping agents, I_t off-road), with reward.scale and the
    optional terms applied. info holds the overlap and off-road totals and each term's reward.
    The episode is truncated after the 80 simulated steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenes: Sequence[Scene] | str | None = None, config: Config | str | None = None,
                 agents: str | None = None, dynamics: str | None = None, replan_every: int | None = None,
                 render_mode: str | None = None):
        self.cfg = config if isinstance(config, Config) else load_config(config)
        if scenes is None or isinstance(scenes, str):
            scenes = SceneDataset(scenes or self.cfg.data.eval_glob)
        if len(scenes) == 0:
            raise ValueError("LogReplayEnv needs at least one scene")
        self.scenes = scenes
        self.settings = dataclasses.replace(EvalSettings.from_config(self.cfg), agents=agents or self.cfg.eval.agents,
                                            dynamics=dynamics or self.cfg.eval.dynamics,
                                            replan_every=int(replan_every or self.cfg.eval.replan_every))
        self.replan_every = self.settings.replan_every
        self.reward = Reward(self.cfg.reward)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.render_mode = render_mode
        px, n, r = self.cfg.raster.raster_px, self.cfg.trajectory.num_waypoints, self.cfg.prompt.num_route_points
        box = lambda *shape: spaces.Box(-STATE_BOUND, STATE_BOUND, shape, np.float32)  # noqa: E731
        self.observation_space = spaces.Dict({
            "raster": spaces.Box(0, 255, (px, px, 3), np.uint8), "ego": box(4),
            "agents": box(MAX_AGENTS, 6), "agents_valid": spaces.MultiBinary(MAX_AGENTS),
            "route": box(r, 2), "route_valid": spaces.MultiBinary(r)})
        self.action_space = spaces.Box(-PLAN_BOUND_M, PLAN_BOUND_M, (n, 2), np.float32)
        self.world: LogReplayWorld | None = None
        self._scene: Scene | None = None  # the last observation (its ego frame places the next plan)
        self._plans: list = []

    @property
    def state(self) -> simulator.SimState | None:
        return None if self.world is None else self.world.states[0]

    # ------------------------------------------------------------------ observation

    def _observation(self) -> dict[str, np.ndarray]:
        scene = self._scene = simulator.observe(self.state)
        frame, t, sdc = scene.ego_frame(), scene.current_time_index, scene.sdc_index
        tr = scene.tracks.in_frame(frame)
        ego = np.array([float(np.hypot(tr.vx[sdc, t], tr.vy[sdc, t])), tr.vx[sdc, t], tr.vy[sdc, t], tr.length[sdc, t]])
        others = np.flatnonzero(tr.valid[:, t] & (np.arange(tr.num_objects) != sdc))
        order = others[np.argsort(np.hypot(tr.x[others, t], tr.y[others, t]), kind="stable")][:MAX_AGENTS]
        agents = np.zeros((MAX_AGENTS, 6), np.float32)
        agents[: len(order)] = np.stack([tr.x[order, t], tr.y[order, t], tr.heading[order, t], tr.vx[order, t],
                                         tr.vy[order, t], tr.length[order, t]], -1)
        valid = np.zeros(MAX_AGENTS, np.int8)
        valid[: len(order)] = 1
        r = self.cfg.prompt.num_route_points
        route_xy, route_ok = np.zeros((r, 2)), np.zeros(r, bool)
        if scene.route is not None:
            route_xy, route_ok = sample_route(scene.route.in_frame(frame), r, self.cfg.prompt.route_interval)
        clip = lambda a: np.clip(a, -STATE_BOUND, STATE_BOUND).astype(np.float32)  # noqa: E731
        return {"raster": render_raster(scene, self.cfg.raster), "ego": clip(ego), "agents": clip(agents),
                "agents_valid": valid, "route": clip(np.where(route_ok[:, None], route_xy, 0.0)),
                "route_valid": route_ok.astype(np.int8)}

    # ------------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        index = int(options["scene_index"]) if "scene_index" in options else int(self.np_random.integers(len(self.scenes)))
        self.world = LogReplayWorld([self.scenes[index]], self.settings)
        self._plans = []
        return self._observation(), {"scene_index": index, "scenario_id": self.state.log.scenario_id}

    def step(self, action):
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        traj = self.cfg.trajectory
        xy = np.asarray(action, np.float64).reshape(-1, 2)  # (N, 2) ego frame at output_hz
        plan = PlanResult(xy=xy, hz=traj.output_hz, num_parsed=len(xy), parse_ok=True)
        before = self.state
        plan_world, _ = plan_to_world(plan, self._scene, self.settings)  # (H, 2) world frame at sim_hz
        n = min(self.replan_every, before.end - before.timestep)
        self._plans.append((before.timestep - before.start, plan_world))
        self.world.execute([plan_world], n)
        terms = self.reward.waypoint_rewards(self._executed_costs(before, n))  # one term row per 10 Hz step
        st = self.state
        info = {"overlap": float(self._last_costs.overlap.sum()), "offroad": float(self._last_costs.offroad.sum()),
                "timestep": st.timestep, **{f"reward_{k}": float(v.sum()) for k, v in terms.terms.items()}}
        return self._observation(), float(terms.total.sum()), False, bool(st.done), info

    def _executed_costs(self, before: simulator.SimState, n: int) -> WaypointCosts:
        """The costs of the n steps just driven, each 10 Hz step a 'waypoint' of the reward's terms."""
        st = self.state
        ego_xy, ego_heading, corners, valid = executed_boxes(st)
        sdc, t0 = st.sdc, st.start
        size = (float(st.length[sdc, t0]), float(st.width[sdc, t0]))
        costs = score_plans_against(ego_xy[None, -n:], ego_heading[None, -n:], size, corners[:, -n:], valid[:, -n:],
                                    road_edge_index(st.log.roadgraph))  # (1, n)
        pose = before.ego_pose()  # x, y, heading, speed before the segment
        route = st.log.route
        log_xy, log_valid = logged_future(st.log, len(ego_xy))  # the log from its start, as the drive's steps are
        log_error = plan_log_error(ego_xy[-n:], log_xy[-n:], log_valid[-n:])
        wc = waypoint_costs(costs, 0, 1, plan_10hz=ego_xy[-n:], dt=st.dt,
                            route_xy=None if route is None else route.xy,
                            route_valid=None if route is None else route.valid,
                            initial_speed=float(pose[3]), initial_heading=float(pose[2]), origin_xy=pose[:2],
                            log_error_10hz=log_error)
        self._last_costs = wc
        return wc

    def render(self):
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        return draw_frame(self.state, self.state.timestep, tuple(self._plans))


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sim.env:LogReplayEnv")
