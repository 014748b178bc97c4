"""The stateless closed-loop simulator: SimState, reset, step(state, ego_action) -> state, observe(state) -> Scene."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from magnified.types.route import with_route
from magnified.types.scene import Route, Scene, Tracks
from magnified.types.roadgraph import TrafficLights
from sim.agents import AGENT_MODELS, IDMState, idm_init, idm_step, log_replay
from magnified.errors import MagnifiedError

SIM_HZ = 10.0  # [Hz] simulation rate (WOMD's log rate)
HORIZON_STEPS = 80  # steps simulated after the start (8 s at 10 Hz)


class SimulationError(MagnifiedError, ValueError):
    """The simulator was asked for something its state cannot do (stepping past the end, bad actions)."""


@dataclass(frozen=True)
class SimState:
    """One simulated scene at one step. A objects, T = total steps (the log's, extended to the horizon).

    log                 Scene: the original log in the world frame, route built at its current time
    x, y                (A, T) float64 [m] world-frame simulated history (the log up to `start`)
    heading             (A, T) float64 [rad]; vx, vy (A, T) float64 [m/s]
    valid               (A, T) bool: filled up to and including `timestep`, False after it
    length, width, height (A, T) float32 [m]: the logged size where logged, else each object's size at start
    timestep            int: index of the current step
    start               int: the log's current_time_index, where the simulation began
    end                 int: the last step that may be simulated (start + horizon)
    agents              "log" | "idm": how the non-ego objects move
    idm                 IDMState (agents == "idm") or None
    dt                  [s] step length
    """

    log: Scene
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    timestep: int
    start: int
    end: int
    agents: str
    idm: IDMState | None
    dt: float

    @property
    def sdc(self) -> int:
        return self.log.sdc_index

    @property
    def done(self) -> bool:
        return self.timestep >= self.end

    def ego_pose(self) -> np.ndarray:
        """(4,) [x, y, heading, speed] of the ego at the current step, world frame."""
        i, t = self.sdc, self.timestep
        return np.array([self.x[i, t], self.y[i, t], self.heading[i, t], np.hypot(self.vx[i, t], self.vy[i, t])])

    def validate(self) -> None:
        a, t = self.x.shape
        for name in ("y", "heading", "vx", "vy", "valid", "length", "width", "height"):
            if getattr(self, name).shape != (a, t):
                raise SimulationError(f"SimState.{name} must be {(a, t)}, got {getattr(self, name).shape}")
        if self.valid[:, self.timestep + 1:].any():
            raise SimulationError("SimState holds valid states after its current step")
        if not self.start <= self.timestep <= self.end < t:
            raise SimulationError(f"SimState steps out of order: start {self.start}, now {self.timestep}, end {self.end}, T {t}")


def _extend(arr: np.ndarray, total: int, fill) -> np.ndarray:
    """Pad the time axis (axis 1, or 0 for 1-D) of a log array to `total` steps."""
    axis = 0 if arr.ndim == 1 else 1
    extra = total - arr.shape[axis]
    if extra <= 0:
        return arr.copy()
    pad = [(0, 0)] * arr.ndim
    pad[axis] = (0, extra)
    return np.pad(arr, pad, constant_values=fill)


def _size_at_start(values: np.ndarray, valid: np.ndarray, t0: int) -> np.ndarray:
    """(A,) each object's logged size at t0, else at its nearest valid step, else 0."""
    t = np.arange(values.shape[1])
    dist = np.where(valid, np.abs(t[None, :] - t0), np.iinfo(np.int64).max)
    best = dist.argmin(axis=1)
    return np.where(valid.any(axis=1), values[np.arange(len(values)), best], 0.0)


def reset(scene: Scene, agents: str = "log", horizon_steps: int = HORIZON_STEPS, dt: float = 1.0 / SIM_HZ) -> SimState:
    """A simulation of `scene` starting at its current_time_index, its past taken from the log."""
    if agents not in AGENT_MODELS:
        raise SimulationError(f"unknown agent model {agents!r} (known: {', '.join(AGENT_MODELS)})")
    log = with_route(scene.in_world_frame())
    tr, t0 = log.tracks, log.current_time_index
    total = max(tr.num_steps, t0 + horizon_steps + 1)
    past = np.zeros((tr.num_objects, total), bool)
    past[:, : t0 + 1] = True
    valid = _extend(tr.valid, total, False) & past
    sizes = {}
    for name in ("length", "width", "height"):
        logged = _extend(getattr(tr, name), total, 0.0)
        const = _size_at_start(getattr(tr, name), tr.valid, t0)[:, None]
        sizes[name] = np.where(_extend(tr.valid, total, False), logged, const).astype(np.float32)
    arrays = {name: np.where(valid, _extend(getattr(tr, name).astype(np.float64), total, 0.0), 0.0)
              for name in ("x", "y", "heading", "vx", "vy")}
    idm = idm_init(log) if agents == "idm" else None
    return SimState(log=log, valid=valid, timestep=t0, start=t0, end=t0 + horizon_steps, agents=agents,
                    idm=idm, dt=float(dt), **arrays, **sizes)


def step(state: SimState, ego_action: np.ndarray) -> SimState:
    """The state one step later: the ego moves to `ego_action` = (x, y, heading, speed) [world frame],
    the other objects by the state's agent model (from everyone's positions at the current step)."""
    if state.done:
        raise SimulationError(f"cannot step past the horizon (step {state.end})")
    action = np.asarray(ego_action, np.float64).reshape(-1)
    if action.shape != (4,) or not np.all(np.isfinite(action)):
        raise SimulationError(f"ego_action must be 4 finite numbers (x, y, heading, speed), got {ego_action!r}")
    t, t1, sdc = state.timestep, state.timestep + 1, state.sdc
    nxt = log_replay(state.log, t1)
    x, y, heading, vx, vy, ok = (np.array(v) for v in (nxt.x, nxt.y, nxt.heading, nxt.vx, nxt.vy, nxt.valid))
    idm = state.idm
    if idm is not None:
        xy_now = np.stack([state.x[:, t], state.y[:, t]], -1)  # (A, 2)
        vel_now = np.stack([state.vx[:, t], state.vy[:, t]], -1)  # (A, 2)
        idm, pos, head, vel = idm_step(idm, xy_now, vel_now, state.length[:, t].astype(np.float64),
                                       state.valid[:, t], state.dt)
        c, s = idm.controlled, idm.static
        x, y, heading = np.where(c, pos[:, 0], x), np.where(c, pos[:, 1], y), np.where(c, head, heading)
        vx, vy = np.where(c, vel[:, 0], vx), np.where(c, vel[:, 1], vy)
        t0 = state.start
        x, y, heading = (np.where(s, getattr(state, n)[:, t0], v) for n, v in (("x", x), ("y", y), ("heading", heading)))
        vx, vy = np.where(s, 0.0, vx), np.where(s, 0.0, vy)
        ok = ok | c | s
    x[sdc], y[sdc], heading[sdc] = action[0], action[1], action[2]
    vx[sdc], vy[sdc], ok[sdc] = action[3] * np.cos(action[2]), action[3] * np.sin(action[2]), True
    cols = {}
    for name, col in (("x", x), ("y", y), ("heading", heading), ("vx", vx), ("vy", vy), ("valid", ok)):
        arr = getattr(state, name).copy()
        arr[:, t1] = np.where(ok, col, 0.0) if name != "valid" else col
        cols[name] = arr
    return dataclasses.replace(state, timestep=t1, idm=idm, **cols)


def _remaining_route(route: Route, steps_done: int) -> Route:
    """The route from the current step on: route point k is where the log is k + 1 steps after now.

    The route is time-indexed (magnified.types.route.build_route: one point per 10 Hz step after t0), and
    the model learned to read it that way, so the closed loop drops the steps already simulated
    rather than cutting it spatially at the ego: a spatial cut shifts every point's timing.
    """
    k = max(int(steps_done), 0)
    return Route(route.xy[k:].copy(), route.valid[k:].copy())


def observe(state: SimState) -> Scene:
    """The Scene the policy sees now, in the world frame: the SIMULATED history up to the current step
    (future steps invalid), the log's map, lights and route (from the current step on)."""
    log, total, t = state.log, state.x.shape[1], state.timestep
    tr = log.tracks
    valid = state.valid.copy()
    tracks = Tracks(x=np.where(valid, state.x, 0.0), y=np.where(valid, state.y, 0.0),
                    z=_extend(tr.z, total, 0.0) * valid,
                    heading=np.where(valid, state.heading, 0.0).astype(np.float32),
                    vx=np.where(valid, state.vx, 0.0).astype(np.float32),
                    vy=np.where(valid, state.vy, 0.0).astype(np.float32),
                    length=state.length, width=state.width, height=state.height, valid=valid,
                    object_type=tr.object_type, ids=tr.ids)
    dt = state.dt
    stamps = log.timestamps_s
    if len(stamps) < total:
        last = stamps[-1] if len(stamps) else 0.0
        stamps = np.concatenate([stamps, last + dt * np.arange(1, total - len(stamps) + 1)])
    lights = log.traffic_lights
    if lights is not None and lights.lane_id.shape[0] < total:
        n = total - lights.lane_id.shape[0]
        lights = TrafficLights(np.concatenate([lights.lane_id, np.repeat(lights.lane_id[-1:], n, 0)]),
                               np.concatenate([lights.state, np.repeat(lights.state[-1:], n, 0)]),
                               np.concatenate([lights.stop_xy, np.repeat(lights.stop_xy[-1:], n, 0)]),
                               np.concatenate([lights.valid, np.zeros((n,) + lights.valid.shape[1:], bool)]))
    route = None if log.route is None else _remaining_route(log.route, t - log.current_time_index)
    return dataclasses.replace(log, timestamps_s=stamps, current_time_index=t, tracks=tracks,
                               traffic_lights=lights, route=route)


def executed(state: SimState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The simulated steps start+1..timestep of every object: xy (A, S, 2), heading (A, S), valid (A, S)."""
    sl = slice(state.start + 1, state.timestep + 1)
    return np.stack([state.x[:, sl], state.y[:, sl]], -1), state.heading[:, sl], state.valid[:, sl]
