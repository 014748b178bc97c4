"""highway-env adapter: live episodes as Scenes and plan-following ego stepping (recording: recording.py).

Frames. highway-env draws its world on a screen whose y axis points down, so in its own numbers
a lane's lateral +y (`lane.position(s, +d)`) is the RIGHT of travel, lane 0 of a highway is the
left lane and roundabouts turn clockwise. Read as a right-handed (y-up) frame that world is a
mirror image. Every Scene here is therefore highway-env's world with y negated: positions (x, -y),
headings -h, velocities (vx, -vy). Distances, boxes and overlaps are unchanged; traffic keeps to
the right, roundabouts turn counter-clockwise, and +y is left of travel, as in WOMD.

Map. The road network becomes a Roadgraph in sim.scenes.highway.roads (network_roadgraph).

Time. The adapter steps 0.1 s per step (simulation_frequency a multiple of 10 Hz, policy 10 Hz)
by calling `road.act(); road.step(dt)` itself, plus the env's own per-step hook (intersection-v0
spawns and removes vehicles). highway-env keeps no history, so the adapter records the last
1 s (11 steps) itself. A live Scene has 91 steps like WOMD, current_time_index 10, only steps
0..10 valid, and a route that follows the ego's lane centres at its current speed.
"""
from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass
from typing import Callable

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.objects import Landmark, Obstacle

from magnified.inputs.codec import upsample
from magnified.types.frame import Frame, wrap_angle
from magnified.types.roadgraph import LaneType, Roadgraph
from magnified.types.scene import ObjectType, Route, Scene, Tracks
from sim.dynamics import get_dynamics
from sim.scenes.highway.roads import flip, network_roadgraph


STEP_S = 0.1  # [s] one adapter step (WOMD's 10 Hz)
NUM_STEPS = 91  # WOMD scenario length
CURRENT_INDEX = 10  # WOMD current time index: 1 s of history
VEHICLE_HEIGHT_M = 1.5  # [m] highway-env vehicles are flat; WOMD wants a height
MIN_ROUTE_SPEED = 2.0  # [m/s] a live route advances at least this fast along the lanes
EGO_TRACK_ID = 0

# highway-env's intersection-v0 rewrites these IDMVehicle class attributes when it builds its
# traffic; they are restored before every reset so each episode depends on its seed alone. (Live
# adapters of intersection-v0 and another env stepped in turn in one process still share them.)
_IDM_DEFAULTS = {k: getattr(IDMVehicle, k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}


def _intersection_step(env) -> None:
    """What IntersectionEnv.step does after simulating: drop vehicles that left, maybe spawn one."""
    env._clear_vehicles()
    env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])


@dataclass(frozen=True)
class EnvSpec:
    lane_type: LaneType
    after_step: Callable | None = None  # env-specific work its own step() does after simulating


ENVS: dict[str, EnvSpec] = {
    "highway-v0": EnvSpec(LaneType.FREEWAY),
    "merge-v0": EnvSpec(LaneType.FREEWAY),
    "roundabout-v0": EnvSpec(LaneType.SURFACE_STREET),
    "intersection-v0": EnvSpec(LaneType.SURFACE_STREET, _intersection_step),
}


def env_spec(env_id: str) -> EnvSpec:
    if env_id not in ENVS:
        raise ValueError(f"unsupported highway-env id {env_id!r} (supported: {', '.join(ENVS)})")
    return ENVS[env_id]


# ----------------------------------------------------------------------------- ego and env


class AdapterEgo(IDMVehicle):
    """The controlled vehicle: highway-env's IDM/MOBIL driver until given a plan, then exactly the plan.

    In plan mode each road step pops the next queued pose (x, y, heading, speed), in highway-env
    coordinates; collisions set `crashed` as for any vehicle, but the ego is never pushed.
    """

    plan_mode: bool = False

    def queue_poses(self, poses: np.ndarray) -> None:
        self.plan_mode = True
        self._poses = deque(map(tuple, np.asarray(poses, np.float64)))

    def act(self, action=None) -> None:
        if not self.plan_mode:
            super().act(action)

    def step(self, dt: float) -> None:
        if not self.plan_mode:
            return super().step(dt)
        if not self._poses:
            raise RuntimeError("AdapterEgo: road stepped with no plan pose queued")
        x, y, heading, speed = self._poses.popleft()
        self.position = np.array([x, y], np.float64)
        self.heading, self.speed = float(heading), float(speed)
        if self.impact is not None:  # a collision highway-env resolves by pushing: record it, don't push
            self.crashed, self.impact = True, None
        self.timer += dt
        self.on_state_update()

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        if not self.plan_mode:
            return super().predict_trajectory_constant_speed(times)
        return [self.position + self.velocity * t for t in times], [self.heading] * len(times)


def make_env(env_id: str, config_overrides: dict | None = None):
    """The unwrapped highway-env env, 10 Hz policy steps, rendering off."""
    env_spec(env_id)  # rejects unsupported ids
    config = {"simulation_frequency": 10, "policy_frequency": 10, "offscreen_rendering": True}
    config.update(config_overrides or {})
    sim_hz = config["simulation_frequency"]
    if sim_hz % 10 != 0 or sim_hz <= 0:
        raise ValueError(f"{env_id}: simulation_frequency must be a positive multiple of 10 Hz, got {sim_hz}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # "merge-v0 is out of date"
        env = gym.make(env_id, render_mode=None, config=config, disable_env_checker=True)
    return env


def reset_env(env, seed: int):
    """Reset with `seed` and put an AdapterEgo (IDM-driven for now) in place of the controlled vehicle."""
    for name, value in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, name, value)
    env.reset(seed=int(seed))
    u = env.unwrapped
    old = u.vehicle
    ego = AdapterEgo.create_from(old)
    u.road.vehicles[u.road.vehicles.index(old)] = ego
    u.controlled_vehicles = [ego]
    return ego


def advance(env) -> None:
    """One 0.1 s step of the whole road (and the env's own per-step work)."""
    u = env.unwrapped
    sim_hz = u.config["simulation_frequency"]
    for _ in range(sim_hz // 10):
        u.road.act()
        u.road.step(1.0 / sim_hz)
        u.steps += 1
    u.time += STEP_S
    after_step = env_spec(u.spec.id).after_step
    if after_step is not None:
        after_step(u)


# ----------------------------------------------------------------------------- tracks


@dataclass(frozen=True)
class Snapshot:
    """All road objects at one step: ids (K,) int64; state (K, 6) [x, y, heading, speed, length, width]
    in the Scene frame [m, rad, m/s]; object_type (K,) int8; time_s [s]; ego crashed / on_road flags."""

    ids: np.ndarray
    state: np.ndarray
    object_type: np.ndarray
    time_s: float
    crashed: bool
    on_road: bool


class TrackIds:
    """Stable WOMD track ids for one episode: the ego is EGO_TRACK_ID, others numbered as first seen."""

    def __init__(self) -> None:
        self._ids: dict[int, tuple[object, int]] = {}

    def of(self, obj, ego) -> int:
        if obj is ego:
            return EGO_TRACK_ID
        if id(obj) not in self._ids:  # keeping obj alive keeps id(obj) unique
            self._ids[id(obj)] = (obj, len(self._ids) + 1)
        return self._ids[id(obj)][1]


def snapshot(env, ego, track_ids: TrackIds) -> Snapshot:
    road = env.unwrapped.road
    objs = [o for o in road.vehicles + road.objects if not isinstance(o, Landmark)]
    state = np.array([[o.position[0], -o.position[1], -o.heading, o.speed, o.LENGTH, o.WIDTH] for o in objs],
                     np.float64).reshape(-1, 6)
    state[:, 2] = wrap_angle(state[:, 2])
    kinds = [ObjectType.OTHER if isinstance(o, Obstacle) else ObjectType.VEHICLE for o in objs]
    return Snapshot(np.array([track_ids.of(o, ego) for o in objs], np.int64), state, np.array(kinds, np.int8),
                    float(env.unwrapped.time), bool(ego.crashed), bool(ego.on_road))


def tracks_from_snapshots(snaps: list[Snapshot], num_steps: int, first_index: int, agent_radius_m: float) -> Tracks:
    """Tracks (A, num_steps) with snaps[k] at step first_index + k; rows sorted by id (the ego first).

    Objects that never come within agent_radius_m of the ego are left out.
    """
    all_ids = np.unique(np.concatenate([s.ids for s in snaps]))
    row = {int(i): r for r, i in enumerate(all_ids)}
    a = len(all_ids)
    cols = np.zeros((6, a, num_steps))
    valid = np.zeros((a, num_steps), bool)
    kind = np.zeros(a, np.int8)
    for k, s in enumerate(snaps):
        rows = np.array([row[int(i)] for i in s.ids], np.int64)
        cols[:, rows, first_index + k] = s.state.T
        valid[rows, first_index + k] = True
        kind[rows] = s.object_type
    x, y, heading, speed, length, width = cols
    ego = row[EGO_TRACK_ID]
    both = valid & valid[ego]
    dist = np.where(both, np.hypot(x - x[ego], y - y[ego]), np.inf).min(axis=1)
    keep = np.flatnonzero(dist <= agent_radius_m)
    f32 = lambda v: np.where(valid, v, 0.0).astype(np.float32)[keep]  # noqa: E731
    return Tracks(x=np.where(valid, x, 0.0)[keep], y=np.where(valid, y, 0.0)[keep], z=np.zeros((len(keep), num_steps)),
                  heading=f32(heading), vx=f32(speed * np.cos(heading)), vy=f32(speed * np.sin(heading)),
                  length=f32(length), width=f32(width), height=f32(np.full_like(x, VEHICLE_HEIGHT_M)),
                  valid=valid[keep], object_type=kind[keep], ids=all_ids[keep].astype(np.int64))


# ----------------------------------------------------------------------------- live adapter


@dataclass(frozen=True)
class PlanStep:
    """What step_plan did over S 10 Hz steps, Scene frame: ego_xy (S, 2) [m] and ego_heading (S,) [rad]
    read back from highway-env after each step; crashed (S,) bool and on_road (S,) bool, highway-env's own."""

    ego_xy: np.ndarray
    ego_heading: np.ndarray
    crashed: np.ndarray
    on_road: np.ndarray


class HighwayAdapter:
    """One live highway-env episode as Scenes, with a plan-following ego and IDM traffic.

    `reset` lets highway-env's IDM/MOBIL drive the ego for `warmup_steps` steps so the first Scene
    already has up to 1 s of history. `step_plan` then drives the ego exactly along plans.
    """

    def __init__(self, env_id: str, seed: int, config_overrides: dict | None = None, *,
                 warmup_steps: int = CURRENT_INDEX, map_radius_m: float = 200.0, agent_radius_m: float = 100.0):
        self.env_id, self.spec = env_id, env_spec(env_id)
        self.env = make_env(env_id, config_overrides)
        self.warmup_steps, self.map_radius_m, self.agent_radius_m = warmup_steps, map_radius_m, agent_radius_m
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        self.ego = reset_env(self.env, self.seed)
        self._ids = TrackIds()
        self._history: deque[Snapshot] = deque(maxlen=CURRENT_INDEX + 1)  # the last 1 s
        self._map: tuple[np.ndarray, Roadgraph] | None = None
        self.num_steps = 0
        self._history.append(snapshot(self.env, self.ego, self._ids))
        self.step_idm(self.warmup_steps)

    @property
    def crashed(self) -> bool:
        """highway-env's own collision flag of the ego."""
        return bool(self.ego.crashed)

    @property
    def on_road(self) -> bool:
        """highway-env's own on-road test of the ego (inside its closest lane)."""
        return bool(self.ego.on_road)

    @property
    def time_s(self) -> float:
        return float(self.env.unwrapped.time)

    def ego_pose(self) -> np.ndarray:
        """(4,) [x, y, heading, speed] of the ego now, Scene frame [m, rad, m/s]."""
        e = self.ego
        return np.array([e.position[0], -e.position[1], float(wrap_angle(-e.heading)), e.speed], np.float64)

    def _advance(self) -> None:
        advance(self.env)
        self.num_steps += 1
        self._history.append(snapshot(self.env, self.ego, self._ids))

    def step_idm(self, num_steps: int = 1) -> None:
        """Let highway-env's IDM/MOBIL drive the ego for num_steps steps of 0.1 s."""
        if self.ego.plan_mode:
            self.ego.plan_mode, self.ego.target_lane_index = False, self.ego.lane_index
        for _ in range(num_steps):
            self._advance()

    def step_plan(self, plan_xy: np.ndarray, plan_hz: float = 10.0, num_steps: int | None = None,
                  dynamics: str = "waypoint") -> PlanStep:
        """Drive the ego along plan_xy (N, 2) [m], in its frame now, for num_steps 0.1 s steps (default all).

        Waypoint k is at (k + 1) / plan_hz s; the plan starts at the ego (0, 0) now and is upsampled
        linearly to 10 Hz (magnified.inputs.codec.upsample). With the default "waypoint" dynamics
        the ego sits exactly on each 10 Hz point, heading along the plan's tangent (sim.dynamics).
        The other vehicles run highway-env's IDM and see the ego where it is after each step.
        """
        plan = np.asarray(plan_xy, np.float64).reshape(-1, 2)
        if len(plan) == 0 or not np.all(np.isfinite(plan)):
            raise ValueError(f"step_plan: plan_xy must be a non-empty finite (N, 2) array, got shape {plan.shape}")
        up = upsample(plan, plan_hz, 1.0 / STEP_S)  # (M, 2) ego frame, 10 Hz
        n = len(up) if num_steps is None else int(num_steps)
        if not 1 <= n <= len(up):
            raise ValueError(f"step_plan: num_steps must be in 1..{len(up)} for this plan, got {n}")
        pose0 = self.ego_pose()
        world = Frame((pose0[0], pose0[1]), pose0[2]).to_world(up[:n])  # (n, 2) Scene frame
        roll = get_dynamics(dynamics)(world[None], pose0[None], STEP_S)
        poses = np.concatenate([pose0[None], np.stack([roll.xy[0, :, 0], roll.xy[0, :, 1], roll.heading[0],
                                                       roll.speed[0]], axis=-1)])  # (n+1, 4)
        sub = self.env.unwrapped.config["simulation_frequency"] // 10
        frac = (np.arange(sub) + 1.0) / sub  # road sub-steps within each 0.1 s step
        xy = poses[:-1, None, :2] + frac[None, :, None] * (poses[1:, None, :2] - poses[:-1, None, :2])  # (n, sub, 2)
        rest = np.broadcast_to(poses[1:, None, 2:], (n, sub, 2))
        queued = np.concatenate([xy, rest], axis=-1).reshape(-1, 4)  # (n * sub, 4) Scene frame
        queued[:, 1:3] *= -1.0  # -> highway-env: y and heading negated
        self.ego.queue_poses(queued)
        pose, crashed, on_road = np.zeros((n, 4)), np.zeros(n, bool), np.zeros(n, bool)
        for i in range(n):
            self._advance()
            pose[i], crashed[i], on_road[i] = self.ego_pose(), self.crashed, self.on_road
        return PlanStep(pose[:, :2], pose[:, 2], crashed, on_road)

    def _roadgraph(self) -> Roadgraph:
        """The map around the ego, rebuilt only when the ego has moved a quarter of map_radius_m."""
        centre = self.ego_pose()[:2]
        if self._map is None or np.hypot(*(centre - self._map[0])) > 0.25 * self.map_radius_m:
            r = self.map_radius_m
            box = (centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r)
            self._map = (centre, network_roadgraph(self.env.unwrapped.road.network, self.spec.lane_type, box))
        return self._map[1]

    def _route(self, num_points: int = NUM_STEPS - CURRENT_INDEX - 1) -> Route:
        """Lane centres ahead of the ego at its current speed (10 Hz), along its planned roads if any."""
        net, ego = self.env.unwrapped.road.network, self.ego
        index = ego.lane_index
        route = list(ego.route or [])
        on = [k for k, r in enumerate(route) if r[:2] == index[:2]]
        route = route[on[0]:] if on else None
        lane = net.get_lane(index)
        s = lane.local_coordinates(ego.position)[0]
        step = max(float(ego.speed), MIN_ROUTE_SPEED) * STEP_S
        xy, valid = np.zeros((num_points, 2)), np.zeros(num_points, bool)
        for k in range(num_points):
            s += step
            while s > lane.length:
                nxt = net.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
                if nxt == index:  # the network ends here
                    break
                # Carry on from where the lane's end projects onto the next (not its start: a roundabout
                # entry joins the ring part-way along a ring lane).
                end, over = lane.position(lane.length, 0.0), s - lane.length
                index, lane = nxt, net.get_lane(nxt)
                s = lane.local_coordinates(end)[0] + over
            if s > lane.length:
                break
            xy[k], valid[k] = flip(lane.position(s, 0.0)), True
        return Route(xy, valid)

    def scene(self) -> Scene:
        """The current state as a Scene (Scene frame = world): 91 steps, index 10 now, the past 1 s valid."""
        snaps = list(self._history)
        tracks = tracks_from_snapshots(snaps, NUM_STEPS, CURRENT_INDEX - (len(snaps) - 1), self.agent_radius_m)
        times = snaps[-1].time_s + (np.arange(NUM_STEPS) - CURRENT_INDEX) * STEP_S
        scene = Scene(scenario_id=f"{self.env_id}-seed{self.seed}-step{self.num_steps:05d}", timestamps_s=times,
                      current_time_index=CURRENT_INDEX, sdc_index=0, tracks=tracks, roadgraph=self._roadgraph(),
                      route=self._route())
        scene.validate()
        return scene

    def close(self) -> None:
        self.env.close()
