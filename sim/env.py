"""Gymnasium env `magnified/LogReplay-v0`: drive a log scene by 8 s plans, rewarded -overlap and -off-road."""
from __future__ import annotations

from typing import Any, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from magnified.config import Config, load_config
from magnified.metrics.geometry import box_corners
from magnified.metrics.planning import road_edge_index, score_plans_against
from magnified.inputs.raster import render as render_raster
from magnified.types.route import sample_route
from magnified.types.scene import Frame, Scene
from magnified.inputs.codec import upsample
from sim import simulator
from sim.dynamics import get_dynamics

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
    Each step executes the first `replan_every` 10 Hz steps of the plan through the ego dynamics;
    the reward sums r_t = -(1 - w_o) c_t - w_o I_t over them (c_t overlapping agents, I_t off-road),
    and info holds both terms. The episode is truncated after the 80 simulated steps.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenes: Sequence[Scene] | str | None = None, config: Config | str | None = None,
                 agents: str | None = None, dynamics: str | None = None, replan_every: int | None = None,
                 render_mode: str | None = None):
        self.cfg = config if isinstance(config, Config) else load_config(config)
        if scenes is None or isinstance(scenes, str):
            from sim.scenes.womd import SceneDataset

            scenes = SceneDataset(scenes or self.cfg.data.eval_glob)
        if len(scenes) == 0:
            raise ValueError("LogReplayEnv needs at least one scene")
        self.scenes = scenes
        self.agents = agents or self.cfg.eval.agents
        self.dynamics = get_dynamics(dynamics or self.cfg.eval.dynamics)
        self.replan_every = int(replan_every or self.cfg.eval.replan_every)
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
        self.state: simulator.SimState | None = None
        self._plans: list = []

    # ------------------------------------------------------------------ observation

    def _observation(self) -> dict[str, np.ndarray]:
        scene = simulator.observe(self.state)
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
        self.state = simulator.reset(self.scenes[index], self.agents, simulator.HORIZON_STEPS, 1.0 / self.cfg.trajectory.sim_hz)
        self._plans = []
        return self._observation(), {"scene_index": index, "scenario_id": self.state.log.scenario_id}

    def step(self, action):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        st, traj = self.state, self.cfg.trajectory
        plan = np.asarray(action, np.float64).reshape(-1, 2)  # (N, 2) ego frame
        plan10 = upsample(plan, traj.output_hz, traj.sim_hz)  # (M, 2)
        n = min(self.replan_every, st.end - st.timestep)
        if len(plan10) < n:
            plan10 = np.concatenate([plan10, np.repeat(plan10[-1:] if len(plan10) else np.zeros((1, 2)), n - len(plan10), 0)])
        pose = st.ego_pose()
        world = Frame((float(pose[0]), float(pose[1])), float(pose[2])).to_world(plan10)  # (M, 2) world frame
        self._plans.append((st.timestep - st.start, world))
        rollout = self.dynamics(world[None, :n], pose[None], st.dt)
        overlap, offroad = np.zeros(n), np.zeros(n)
        edges = road_edge_index(st.log.roadgraph)
        sdc = st.sdc
        others = np.flatnonzero(np.arange(st.x.shape[0]) != sdc)
        size = (float(st.length[sdc, st.start]), float(st.width[sdc, st.start]))
        for j in range(n):
            st = simulator.step(st, rollout.pose(j)[0])
            t = st.timestep
            corners = box_corners(st.x[others, t], st.y[others, t], st.heading[others, t],
                                  st.length[others, t], st.width[others, t])[:, None]  # (A-1, 1, 4, 2)
            costs = score_plans_against(np.array([[[st.x[sdc, t], st.y[sdc, t]]]]), np.array([[st.heading[sdc, t]]]),
                                        size, corners, st.valid[others, t][:, None], edges)
            overlap[j], offroad[j] = float(costs.overlap[0, 0]), float(costs.offroad[0, 0])
        self.state = st
        w_o = self.cfg.reward.w_o
        reward = float(-(1.0 - w_o) * overlap.sum() - w_o * offroad.sum())
        info = {"overlap": float(overlap.sum()), "offroad": float(offroad.sum()), "timestep": st.timestep}
        return self._observation(), reward, False, bool(st.done), info

    def render(self):
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        from sim.eval.video import draw_frame

        return draw_frame(self.state, self.state.timestep, tuple(self._plans))


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sim.env:LogReplayEnv")
