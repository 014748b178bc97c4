"""Synthetic traffic: agents driven along paths by IDM with scripted events, yielding at junctions, checked logs."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from magnified.metrics.edges import EdgeIndex, signed_distance_to_edges
from magnified.metrics.geometry import box_circles, box_corners, boxes_overlap
from magnified.types.roadgraph import MapFeature, TrafficLights
from magnified.types.scene import ObjectType
from sim.scenes.synthetic.paths import Path

DT = 0.1  # [s] WOMD step
NUM_STEPS = 91  # 9.1 s at 10 Hz
SDC_CLEARANCE_M = 0.3  # [m] the logged SDC box keeps at least this far from every other valid box
SDC_EDGE_MARGIN_M = 0.3  # [m] every logged SDC corner stays at least this far inside the road edges
LATERAL_MARGIN_M = 0.4  # [m] added to half widths when deciding whether an agent is in a path's corridor
JUNCTION_CLEAR_STEPS = 45  # an agent enters the junction only if no conflicting agent is in it for this long


@dataclass(frozen=True)
class Driver:
    """IDM parameters: a_max [m/s^2] acceleration, b [m/s^2] comfortable and b_max [m/s^2] hardest braking,
    headway [s], s0 [m] standstill gap, a_lat [m/s^2] lateral acceleration accepted in curves,
    anticipation [steps]: agents entering the corridor this soon already count as obstacles."""

    a_max: float = 1.5
    b: float = 2.0
    b_max: float = 8.0
    headway: float = 1.4
    s0: float = 2.5
    a_lat: float = 2.5
    anticipation: int = 15


@dataclass
class Plan:
    """How one object moves along `path` over NUM_STEPS steps.

    mode: "idm" (drives, reacting to earlier-simulated agents), "static" (parked / queued) or "walk"
    (constant speed v_des from step walk_start). tags: lane keys it uses; only agents sharing a tag react
    to each other. order: agents are simulated in increasing order, each reacting to those before it.
    Events: from step brake_at it brakes at brake_decel [m/s^2] down to brake_to [m/s]; until step
    hold_until it waits behind a virtual stopped car; control "stop" / "signal" applies at stop_line_s
    [m] (signal: stops where red[t]); junction (s_in, s_out) [m] with connector id for yielding.
    """

    object_type: ObjectType
    size: tuple[float, float, float]  # length, width, height [m]
    path: Path
    s_init: float
    v_init: float = 0.0
    v_des: float = 0.0
    mode: str = "idm"
    tags: frozenset = frozenset()
    order: float = 0.0
    driver: Driver = field(default_factory=Driver)
    brake_at: int = -1
    brake_decel: float = 0.0
    brake_to: float = 0.0
    hold_until: int = -1
    control: str = ""
    stop_line_s: float = math.inf
    red: np.ndarray | None = None
    junction: tuple[float, float] | None = None
    connector: int = 0
    walk_start: int = 0
    sensor_range_m: float = 80.0
    role: str = ""

    @property
    def length(self) -> float:
        return self.size[0]

    @property
    def width(self) -> float:
        return self.size[1]


@dataclass
class Motion:
    """Simulated motion of one plan: s (T,) arclength [m], xy (T, 2) [m], heading (T,) [rad]."""

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray


def _allowed_speed(path: Path, a_lat: float, b: float) -> list[float]:
    """Per metre of path, the speed [m/s] that lets a driver brake at b in time for every curve ahead."""
    grid = np.arange(0.0, path.length + 1.0, 1.0)
    kappa = np.abs(np.interp(grid, path.s, path.curvature))
    v_curve2 = a_lat / np.maximum(kappa, 1e-4)  # (G,) [m^2/s^2]
    # v(s)^2 = min over s' >= s of v_curve(s')^2 + 2 b (s' - s): a reverse running minimum.
    val = v_curve2 + 2.0 * b * grid
    return np.sqrt(np.minimum.accumulate(val[::-1])[::-1] - 2.0 * b * grid).tolist()


def _obstacles(p: Plan, earlier: list[tuple[Plan, Motion]]) -> list[tuple[list, list, list, list]]:
    """For every earlier agent that shares a tag with p and enters p's corridor: per step whether it is
    in the corridor within the anticipation window, its arclength along p's path, its speed along it,
    and its half extent along it."""
    cands = [(q, m) for q, m in earlier if q.tags & p.tags]
    if not cands:
        return []
    t = NUM_STEPS
    pts = np.concatenate([m.xy for _, m in cands])  # (J*T, 2)
    s_on, lat = p.path.project(pts)
    s_on, lat = s_on.reshape(len(cands), t), lat.reshape(len(cands), t)  # (J, T)
    _, path_h = p.path.at(s_on)
    dth = np.stack([m.heading for _, m in cands]) - path_h  # (J, T)
    c, s = np.abs(np.cos(dth)), np.abs(np.sin(dth))
    lj = np.array([q.length for q, _ in cands])[:, None]
    wj = np.array([q.width for q, _ in cands])[:, None]
    lat_ext = s * lj / 2 + c * wj / 2
    along_ext = c * lj / 2 + s * wj / 2
    inside = ((np.abs(lat) < p.width / 2 + lat_ext + LATERAL_MARGIN_M)
              & (s_on > 0.5) & (s_on < p.path.length - 0.5))  # (J, T)
    h = p.driver.anticipation
    csum = np.concatenate([np.zeros((len(cands), 1)), np.cumsum(inside, axis=1)], axis=1)  # (J, T+1)
    hi = np.minimum(np.arange(t) + h + 1, t)
    soon = (csum[:, hi] - csum[:, :t]) > 0  # (J, T) in the corridor at some step of [t, t+h]
    v_on = np.gradient(s_on, DT, axis=1)
    return [(soon[j].tolist(), s_on[j].tolist(), v_on[j].tolist(), along_ext[j].tolist())
            for j in range(len(cands)) if soon[j].any()]


def _junction_busy(p: Plan, earlier: list[tuple[Plan, Motion]], conflicts: set[frozenset]) -> list[bool] | None:
    """(T,) whether some earlier conflicting agent is in the junction within JUNCTION_CLEAR_STEPS."""
    if p.junction is None:
        return None
    occ = np.zeros(NUM_STEPS, bool)
    for q, m in earlier:
        if q.junction is None or frozenset((p.connector, q.connector)) not in conflicts:
            continue
        s_in, s_out = q.junction
        occ |= (m.s > s_in - q.length / 2 - 1.0) & (m.s < s_out + q.length / 2 + 1.0)
    if not occ.any():
        return None
    csum = np.concatenate([[0], np.cumsum(occ)])
    hi = np.minimum(np.arange(NUM_STEPS) + JUNCTION_CLEAR_STEPS + 1, NUM_STEPS)
    return ((csum[hi] - csum[:NUM_STEPS]) > 0).tolist()


def _drive(p: Plan, obstacles: list, busy: list[bool] | None) -> np.ndarray:
    """IDM rollout along p.path: (T,) arclengths [m]."""
    dr = p.driver
    half = p.length / 2
    allowed = _allowed_speed(p.path, dr.a_lat, dr.b)
    last_cell = len(allowed) - 1
    end = p.path.length
    red = p.red.tolist() if p.red is not None else None
    sqrt_ab = 2.0 * math.sqrt(dr.a_max * dr.b)
    s, v = p.s_init, p.v_init
    out = [s]
    braking = False
    v_des = p.v_des
    control = p.control if s + half < p.stop_line_s else ""
    stopped_steps = 0
    hold_at = s + half + dr.s0 + 0.3
    for t in range(NUM_STEPS - 1):
        if 0 <= p.brake_at <= t and not braking:
            braking, v_des = True, min(v_des, p.brake_to)
        v0 = min(v_des, allowed[min(int(s), last_cell)])
        if v0 < 0.1:
            acc = -min(dr.b_max, 3.0 * v)
        elif v <= v0:
            acc = dr.a_max * (1.0 - (v / v0) ** 4)
        else:
            acc = -min(dr.b_max, 3.0 * (v - v0))
        gap, v_lead = math.inf, 0.0
        for soon, s_on, v_on, ext in obstacles:
            if soon[t]:
                so = s_on[t]
                if so > s:
                    g = so - ext[t] - s - half
                    if g < gap:
                        gap, v_lead = g, v_on[t]
        if t < p.hold_until:
            g = hold_at - s - half
            if g < gap:
                gap, v_lead = g, 0.0
        if control:
            g = p.stop_line_s - s - half
            if g < -0.5:
                control = ""
            else:
                blocked = busy is not None and busy[t]
                if control == "stop":
                    if v < 0.3 and g < 6.0:
                        stopped_steps += 1
                    stop = stopped_steps < 10 or blocked
                    if not stop:
                        control = ""  # stopped, clear: committed to go
                else:  # signal: stop for red (or a busy junction) unless too close to stop comfortably
                    stop = (red is not None and red[t]) or blocked
                    stop = stop and (v < 0.5 or v * v <= 2.0 * 4.0 * max(g - 0.5, 0.01))
                if stop and g < gap:
                    gap, v_lead = g, 0.0
        if gap < math.inf:
            dv = v - v_lead
            s_star = dr.s0 + max(0.0, v * dr.headway + v * dv / sqrt_ab)
            acc -= dr.a_max * (s_star / max(gap, 0.05)) ** 2
            if v < 0.05 and v_lead < 0.3 and gap < dr.s0 + 3.0:
                acc = min(acc, 0.0)  # stay put behind a standing obstacle instead of creeping up to it
        if braking and v > v_des + 0.05:
            acc = min(acc, -p.brake_decel)
        acc = max(-dr.b_max, min(acc, dr.a_max))
        nv = v + acc * DT
        if nv < 0.0:
            s += v * v / (-2.0 * acc) if acc < 0 else 0.0
            nv = 0.0
        else:
            s += 0.5 * (v + nv) * DT
        v = nv
        if s > end:
            s = end
        out.append(s)
    return np.asarray(out)


def simulate(plans: list[Plan], conflicts: set[frozenset] | None = None) -> tuple[list[Motion], list[int]]:
    """Motions of every plan (in plan order) and the simulation order (plan indices)."""
    conflicts = conflicts or set()
    order = sorted(range(len(plans)), key=lambda i: (plans[i].order, i))
    motions: list[Motion | None] = [None] * len(plans)
    done: list[tuple[Plan, Motion]] = []
    steps = np.arange(NUM_STEPS)
    for i in order:
        p = plans[i]
        if p.mode == "static":
            s = np.full(NUM_STEPS, p.s_init)
        elif p.mode == "walk":
            s = np.minimum(p.s_init + p.v_des * DT * np.maximum(steps - p.walk_start, 0), p.path.length)
        else:
            s = _drive(p, _obstacles(p, done), _junction_busy(p, done, conflicts))
        xy, heading = p.path.at(s)
        motions[i] = Motion(s, xy, heading)
        done.append((p, motions[i]))
    return motions, order  # type: ignore[return-value]


# ----------------------------------------------------------------------------- drafts and samplers

FIRST = -1e9  # simulation order of agents that react to no one (parked cars, pedestrians)


@dataclass
class Draft:
    """A scene before simulation: map features, edge segments (S, 2, 2), plans (plans[sdc] is the SDC),
    junction conflicts between connector ids, and optional signal states."""

    layout: str
    situation: str
    features: tuple[MapFeature, ...]
    edges: np.ndarray
    plans: list[Plan]
    sdc: int
    conflicts: set = field(default_factory=set)
    lights: TrafficLights | None = None


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def vehicle_size(rng: np.random.Generator, truck_p: float = 0.1) -> tuple[float, float, float]:
    if rng.random() < truck_p:
        return (_u(rng, 7.0, 12.0), _u(rng, 2.4, 2.6), _u(rng, 3.0, 4.0))
    return (_u(rng, 4.2, 5.2), _u(rng, 1.8, 2.05), _u(rng, 1.45, 1.8))


def sdc_size(rng: np.random.Generator) -> tuple[float, float, float]:
    return (_u(rng, 4.8, 5.2), _u(rng, 2.0, 2.1), 1.75)


def ped_size(rng: np.random.Generator) -> tuple[float, float, float]:
    return (_u(rng, 0.7, 0.9), _u(rng, 0.7, 0.9), _u(rng, 1.5, 1.9))


def cyclist_size(rng: np.random.Generator) -> tuple[float, float, float]:
    return (_u(rng, 1.7, 1.9), _u(rng, 0.7, 0.9), 1.7)


def driver(rng: np.random.Generator, sdc: bool = False) -> Driver:
    if sdc:
        return Driver(a_max=_u(rng, 1.5, 2.5), b=2.5, b_max=8.0, headway=_u(rng, 1.3, 1.8), s0=_u(rng, 2.5, 4.0),
                      a_lat=_u(rng, 2.0, 2.8), anticipation=20)
    return Driver(a_max=_u(rng, 1.2, 2.2), b=_u(rng, 1.8, 3.0), b_max=8.0, headway=_u(rng, 1.0, 1.8),
                  s0=_u(rng, 2.0, 3.5), a_lat=_u(rng, 2.0, 3.0))


# ----------------------------------------------------------------------------- checks


def agent_corners(xy: np.ndarray, heading: np.ndarray, sizes: np.ndarray, inflate: float = 0.0) -> np.ndarray:
    """(A, T, 4, 2) box corners of (A, T, 2) centres, (A, T) headings and (A, 2) length/width [m]."""
    return box_corners(xy[..., 0], xy[..., 1], heading, sizes[:, None, 0] + 2 * inflate, sizes[:, None, 1] + 2 * inflate)


def overlap_matrix(corners: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(A, A) bool: boxes i and j overlap at some step where both are valid."""
    a = len(corners)
    centre, radius = box_circles(corners)  # (A, T, 2), (A, T)
    ii, jj = np.triu_indices(a, 1)
    near = (np.linalg.norm(centre[ii] - centre[jj], axis=-1) < radius[ii] + radius[jj]) & valid[ii] & valid[jj]
    pi, ti = np.nonzero(near)
    out = np.zeros((a, a), bool)
    if len(pi):
        hit = boxes_overlap(corners[ii[pi], ti], corners[jj[pi], ti])
        out[ii[pi[hit]], jj[pi[hit]]] = True
    return out | out.T


def sdc_overlaps(xy: np.ndarray, heading: np.ndarray, sizes: np.ndarray, valid: np.ndarray, sdc: int) -> np.ndarray:
    """(A,) bool: agents whose box comes within SDC_CLEARANCE_M of the SDC's at a step where both are valid."""
    ego = agent_corners(xy[sdc:sdc + 1], heading[sdc:sdc + 1], sizes[sdc:sdc + 1], SDC_CLEARANCE_M)  # (1, T, 4, 2)
    others = agent_corners(xy, heading, sizes)  # (A, T, 4, 2)
    hit = boxes_overlap(ego, others) & valid & valid[sdc]  # (A, T)
    hit[sdc] = False
    return hit.any(axis=1)


def sdc_on_road(xy: np.ndarray, heading: np.ndarray, size: np.ndarray, edges: np.ndarray) -> bool:
    """Whether every corner of the SDC box at every step is at least SDC_EDGE_MARGIN_M inside the road."""
    corners = box_corners(xy[:, 0], xy[:, 1], heading, size[0], size[1])  # (T, 4, 2)
    sd = signed_distance_to_edges(corners, EdgeIndex(edges))
    return bool(np.all(sd <= -SDC_EDGE_MARGIN_M))
