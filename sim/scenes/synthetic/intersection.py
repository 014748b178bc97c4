"""Synthetic 4-way intersections: the map (lanes through the junction, curbs, crosswalks, stop signs) and its traffic."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from magnified.types.roadgraph import MapFeature, RoadEdgeType, TrafficLights
from magnified.types.scene import ObjectType
from sim.scenes.synthetic.roads import LANE_STEP_M, EDGE_STEP_M, MapBuilder, RoadLineType
from sim.scenes.synthetic.paths import Path, arc, concat_paths, densify
from sim.scenes.synthetic.traffic import (FIRST, NUM_STEPS, Draft, Driver, Plan, _u, cyclist_size, driver, ped_size,
                                   sdc_size, vehicle_size)


def fillet(p0, u0, p1, u1, step: float = 0.5) -> np.ndarray:
    """A turn from point p0 heading u0 to point p1 heading u1 (unit vectors, not parallel): straight,
    the largest circular arc tangent to both lines, straight. Points (N, 2)."""
    p0, u0, p1, u1 = (np.asarray(v, np.float64) for v in (p0, u0, p1, u1))
    mat = np.stack([u0, -u1], axis=1)
    t0, t1 = np.linalg.solve(mat, p1 - p0)  # corner c = p0 + t0 u0 = p1 + t1 u1 (t1 < 0)
    corner = p0 + t0 * u0
    r = min(t0, -t1)
    a, b = corner - r * u0, corner + r * u1
    left = u0[0] * u1[1] - u0[1] * u1[0] > 0
    normal = np.array([-u0[1], u0[0]]) if left else np.array([u0[1], -u0[0]])
    centre = a + r * normal
    ang0 = np.arctan2(*(a - centre)[::-1])
    ang1 = np.arctan2(*(b - centre)[::-1])
    sweep = np.mod(ang1 - ang0, 2 * np.pi) if left else -np.mod(ang0 - ang1, 2 * np.pi)
    return np.concatenate([densify(np.stack([p0, a]), LANE_STEP_M), arc(centre, r, ang0, ang0 + sweep, step),
                           densify(np.stack([b, p1]), LANE_STEP_M)])


@dataclass
class Movement:
    """One way through the junction: incoming lane -> connector -> outgoing lane, with its path and the
    arclengths [m] where the connector starts and ends and where the stop line is."""

    arm: int
    turn: str
    lane_index: int
    in_lane: int
    connector: int
    out_lane: int
    out_arm: int
    path: Path
    s_stop: float
    s_in: float
    s_out: float


@dataclass
class IntersectionMap:
    """A built 4-way intersection. Arm a points along angle a*pi/2 from the centre (0, 0)."""

    features: tuple[MapFeature, ...]
    edges: np.ndarray
    n_lanes: list[int]
    half_width: list[float]  # H [m]: road centre to edge, per arm
    junction_r: list[float]  # D [m]: distance from the centre where connectors start, per arm
    arm_length: float
    lane_w: float
    park_w: float
    speed_mps: list[float]
    in_lanes: list[list[int]]
    out_lanes: list[list[int]]
    out_paths: list[list[Path]]
    movements: list[Movement]
    conflicts: set[frozenset]
    connectors_of_arm: list[list[int]]
    crosswalk_r: list[float]  # centre-line distance of each arm's crosswalk [m] (0: none)
    control: str

    def axes(self, arm: int) -> tuple[np.ndarray, np.ndarray]:
        return arm_axes(arm)


def arm_axes(arm: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors of arm `arm`: e out of the junction along it, n to its left."""
    phi = arm * 0.5 * np.pi
    return np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])


STOP_LINE_GAP_M = 5.0  # [m] from the connector start back to the stop line
CROSSWALK_M = (0.5, 4.0)  # [m] crosswalk span, measured from the connector start outwards
CONFLICT_M = 2.8  # [m] connectors from different arms closer than this conflict


def build_intersection(n_lanes: tuple[int, int], lane_w: float, park_w: float, curb_r: float,
                       arm_length: float, speeds: tuple[float, float], control: str, crosswalks: bool) -> IntersectionMap:
    """Two straight two-way roads crossing at right angles; n_lanes/speeds per road (arms 0,2 and 1,3)."""
    mb = MapBuilder()
    nl = [n_lanes[a % 2] for a in range(4)]
    half = [nl[a] * lane_w + park_w for a in range(4)]
    jr = [half[(a + 1) % 4] + curb_r for a in range(4)]
    ax = [arm_axes(a) for a in range(4)]
    big = arm_length
    speed = [speeds[a % 2] for a in range(4)]
    in_xy, out_xy, in_ids, out_ids = [], [], [], []
    for a in range(4):
        e, nrm = ax[a]
        ins = [np.stack([big * e + (k + 0.5) * lane_w * nrm, jr[a] * e + (k + 0.5) * lane_w * nrm]) for k in range(nl[a])]
        outs = [np.stack([jr[a] * e - (k + 0.5) * lane_w * nrm, big * e - (k + 0.5) * lane_w * nrm]) for k in range(nl[a])]
        in_xy.append([densify(p, LANE_STEP_M) for p in ins])
        out_xy.append([densify(p, LANE_STEP_M) for p in outs])
        in_ids.append([mb.lane(p, speed[a]) for p in in_xy[a]])
        out_ids.append([mb.lane(p, speed[a]) for p in out_xy[a]])
        for k in range(nl[a] - 1):
            mb.neighbours(in_ids[a][k], in_ids[a][k + 1])
            mb.neighbours(out_ids[a][k], out_ids[a][k + 1])
    movements: list[Movement] = []
    conn_of_arm: list[list[int]] = [[] for _ in range(4)]
    conn_xy: dict[int, np.ndarray] = {}
    for a in range(4):
        e, nrm = ax[a]
        for k in range(nl[a]):
            start = in_xy[a][k][-1]
            turns = [("straight", (a + 2) % 4, k)]
            if k == 0:
                turns.append(("left", (a + 3) % 4, 0))
            if k == nl[a] - 1:
                turns.append(("right", (a + 1) % 4, nl[(a + 1) % 4] - 1))
            for turn, b, kb in turns:
                end = out_xy[b][kb][0]
                if turn == "straight":
                    xy = densify(np.stack([start, end]), LANE_STEP_M)
                else:
                    xy = fillet(start, -e, end, ax[b][0])
                cid = mb.lane(xy, speed[a] if turn == "straight" else min(speed[a], 8.0))
                mb.connect(in_ids[a][k], cid)
                mb.connect(cid, out_ids[b][kb])
                conn_xy[cid] = xy
                conn_of_arm[a].append(cid)
                s_stop = float(np.hypot(*np.diff(in_xy[a][k], axis=0).T).sum()) - STOP_LINE_GAP_M
                path, starts = concat_paths([in_xy[a][k], xy, out_xy[b][kb]])
                movements.append(Movement(a, turn, k, in_ids[a][k], cid, out_ids[b][kb], b, path,
                                          s_stop, starts[1], starts[2]))
    # Two connectors conflict when they come close and start from different arms.
    cids = list(conn_xy)
    pts = np.concatenate([conn_xy[c][::2] for c in cids] + [conn_xy[c][-1:] for c in cids])  # (P, 2)
    owner = np.concatenate([np.full(len(conn_xy[c][::2]), i) for i, c in enumerate(cids)] + [np.arange(len(cids))])
    arm = np.array([m.arm for m in movements])[owner]
    near = (((pts[:, None] - pts[None]) ** 2).sum(-1) < CONFLICT_M ** 2) & (arm[:, None] != arm[None])  # (P, P)
    pi, pj = np.nonzero(near)
    conflicts = {frozenset((cids[a], cids[b])) for a, b in set(zip(owner[pi].tolist(), owner[pj].tolist()))}

    # Road lines.
    for a in range(4):
        e, nrm = ax[a]
        line = lambda y, r0=jr[a]: np.stack([r0 * e + y * nrm, big * e + y * nrm])  # noqa: E731
        mb.road_line(line(0.0), RoadLineType.SOLID_DOUBLE_YELLOW)
        for k in range(1, nl[a]):
            mb.road_line(line(k * lane_w), RoadLineType.BROKEN_SINGLE_WHITE)
            mb.road_line(line(-k * lane_w), RoadLineType.BROKEN_SINGLE_WHITE)
        if park_w > 0:
            mb.road_line(line(nl[a] * lane_w), RoadLineType.SOLID_SINGLE_WHITE)
            mb.road_line(line(-nl[a] * lane_w), RoadLineType.SOLID_SINGLE_WHITE)
    # Corner edges, one per quadrant: in along arm a's incoming side, round the curb, out along arm a+1.
    for a in range(4):
        e, nrm = ax[a]
        b = (a + 1) % 4
        centre = jr[a] * e + jr[b] * nrm
        phi = a * 0.5 * np.pi
        curb = arc(centre, curb_r, phi - 0.5 * np.pi, phi - np.pi, step=0.5)
        xy = np.concatenate([densify(np.stack([big * e + half[a] * nrm, jr[a] * e + half[a] * nrm]), EDGE_STEP_M),
                             curb, densify(np.stack([half[b] * e + jr[b] * nrm, half[b] * e + big * nrm]), EDGE_STEP_M)])
        mb.road_edge(xy, RoadEdgeType.BOUNDARY)
    cw_r = [0.0] * 4
    for a in range(4):
        e, nrm = ax[a]
        r0, r1 = jr[a] + CROSSWALK_M[0], jr[a] + CROSSWALK_M[1]
        if crosswalks:
            h = half[a]
            mb.crosswalk(np.stack([r0 * e - h * nrm, r1 * e - h * nrm, r1 * e + h * nrm, r0 * e + h * nrm]))
            cw_r[a] = 0.5 * (r0 + r1)
        if control == "stop":
            mb.stop_sign((jr[a] + STOP_LINE_GAP_M) * e + (half[a] + 1.0) * nrm, in_ids[a])
    out_paths = [[Path.from_xy(p) for p in out_xy[a]] for a in range(4)]
    return IntersectionMap(mb.features(), mb.edge_segments(), nl, half, jr, big, lane_w, park_w, speed,
                           in_ids, out_ids, out_paths, movements, conflicts, conn_of_arm, cw_r, control)


# ----------------------------------------------------------------------------- traffic

GO, CAUTION, STOP = 6, 5, 4  # WOMD TrafficSignalState


def _signal_states(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    """A signal pattern and per-road (2, T) states: road 0 carries the SDC's arm."""
    t = np.arange(NUM_STEPS)
    pattern = ("red_to_green", "green", "green_to_red")[int(rng.choice(3, p=[0.5, 0.25, 0.25]))]
    st = np.full((2, NUM_STEPS), STOP, np.int8)
    if pattern == "red_to_green":
        tg = int(rng.integers(15, 60))
        st[0] = np.where(t < tg, STOP, GO)
        st[1] = np.where(t < tg - 50, GO, np.where(t < tg - 20, CAUTION, STOP))
    elif pattern == "green":
        st[0] = GO
    else:
        ty = int(rng.integers(25, 60))
        st[0] = np.where(t < ty, GO, np.where(t < ty + 30, CAUTION, STOP))
        st[1] = np.where(t < ty + 50, STOP, GO)
    return pattern, st


def _approach(rng: np.random.Generator, stopping: bool, speed: float, d_lo: float, d_hi: float) -> tuple[float, float]:
    """(distance of the front to the stop line [m], speed [m/s]) of an approaching vehicle."""
    d = _u(rng, d_lo, d_hi)
    v = speed * _u(rng, 0.6, 1.0)
    if stopping:
        v = min(v, math.sqrt(2.0 * 1.8 * max(d - 4.0, 0.0)))
    return d, v


def intersection_draft(rng: np.random.Generator, layout: str = "intersection") -> Draft:
    """A 4-way intersection under all-way stop signs or signals; the SDC comes in on arm 0."""
    control = "signal" if rng.random() < 0.6 else "stop"
    n_lanes = (int(rng.integers(1, 3)), int(rng.integers(1, 3)))
    im = build_intersection(n_lanes, _u(rng, 3.2, 3.7), 2.4 if rng.random() < 0.35 else 0.0, _u(rng, 5.0, 10.0),
                            140.0, (_u(rng, 10.0, 15.0), _u(rng, 9.0, 14.0)), control, rng.random() < 0.8)
    pattern, states = _signal_states(rng) if control == "signal" else ("stop", None)
    turn = ("straight", "left", "right")[int(rng.choice(3, p=[0.45, 0.3, 0.25]))]
    sdc_moves = [m for m in im.movements if m.arm == 0 and m.turn == turn]
    move = sdc_moves[int(rng.integers(len(sdc_moves)))]
    plans: list[Plan] = []

    def add(m, dist: float, v: float, size, drv: Driver, role: str = "", sensor: float = 80.0) -> Plan:
        """A vehicle on movement m with its front `dist` [m] before the stop line."""
        red = None if states is None else states[m.arm % 2] != GO
        s0 = m.s_stop - dist - size[0] / 2
        p = Plan(ObjectType.VEHICLE, size, m.path, s0, v, im.speed_mps[m.arm] * _u(rng, 0.9, 1.05),
                 tags=frozenset({m.in_lane, m.connector, m.out_lane}), order=m.s_in - s0, driver=drv,
                 control=control, stop_line_s=m.s_stop, red=red, junction=(m.s_in, m.s_out), connector=m.connector,
                 role=role, sensor_range_m=sensor)
        plans.append(p)
        return p

    def lane_moves(arm: int, k: int):
        return [m for m in im.movements if m.arm == arm and m.lane_index == k]

    def queue(arm: int, k: int, stopping: bool, first_dist: float, count: int, skip=None) -> float:
        """`count` vehicles on incoming lane (arm, k) from first_dist [m] back; returns the rear's distance."""
        dist = first_dist
        for _ in range(count):
            opts = lane_moves(arm, k)
            m = opts[int(rng.integers(len(opts)))]
            size = vehicle_size(rng, 0.06)
            v = 0.0 if stopping and dist < 12.0 else (_approach(rng, stopping, im.speed_mps[arm], dist, dist)[1])
            add(m, dist, v, size, driver(rng))
            dist += size[0] + _u(rng, 2.0, 3.5) + v * _u(rng, 1.0, 2.5)
        return dist

    # The SDC, possibly behind a queue.
    red0 = states is not None and states[0, 0] != GO
    stop_first = control == "stop" or red0
    size = sdc_size(rng)
    if stop_first and rng.random() < 0.5:
        ahead = int(rng.integers(0, 3))
        rear = queue(0, move.lane_index, True, _u(rng, 1.5, 3.0), ahead)
        dist, v = rear + _u(rng, 0.5, 1.5) + (0.0 if ahead else _u(rng, 1.0, 2.0)), 0.0
    else:
        dist, v = _approach(rng, stop_first, im.speed_mps[0], 10.0, 55.0)
        if pattern == "green":
            queue(0, move.lane_index, False, max(1.0, dist - _u(rng, 25, 45)), int(rng.random() < 0.5))
    sdc = add(move, dist, v, size, driver(rng, sdc=True), role="sdc")
    sdc.v_des = min(sdc.v_des, 14.0)
    sdc_index = len(plans) - 1
    queue(0, move.lane_index, False, dist + size[0] + _u(rng, 8, 25), int(rng.integers(0, 3)))
    # Other approaches.
    for arm in range(4):
        for k in range(im.n_lanes[arm]):
            if arm == 0 and k == move.lane_index:
                continue
            stopping = control == "stop" or (states is not None and states[arm % 2, 0] != GO)
            if rng.random() < 0.75:
                first = _u(rng, 1.5, 4.0) if stopping and rng.random() < 0.5 else _u(rng, 8.0, 60.0)
                queue(arm, k, stopping, first, int(rng.integers(1, 3)))
        for k, path in enumerate(im.out_paths[arm]):
            if rng.random() < 0.4:
                size = vehicle_size(rng, 0.06)
                s0 = _u(rng, 8.0, 50.0)
                v = im.speed_mps[arm] * _u(rng, 0.6, 1.0)
                plans.append(Plan(ObjectType.VEHICLE, size, path, s0, v, v, tags=frozenset({im.out_lanes[arm][k]}),
                                  order=-1000.0 - s0, driver=driver(rng)))
    if rng.random() < 0.35:  # a cyclist keeping to the right of an approach, slowing the cars behind it
        arm = int(rng.integers(4))
        opts = [m for m in im.movements if m.arm == arm and m.lane_index == im.n_lanes[arm] - 1 and m.turn != "left"
                and not (arm == 0 and m.lane_index == move.lane_index)]
        if opts:
            m = opts[int(rng.integers(len(opts)))]
            bike = add(m, _u(rng, 15.0, 60.0), _u(rng, 3.0, 6.0), cyclist_size(rng),
                       Driver(a_max=1.0, b=2.0, b_max=5.0, headway=1.0, s0=1.5, a_lat=1.5))
            bike.object_type, bike.v_des = ObjectType.CYCLIST, _u(rng, 3.5, 6.0)
    _junction_extras(rng, im, plans)
    lights = None
    if states is not None:
        lights = _lights(im, states)
    return Draft(layout, f"{control}_{pattern}_{turn}" if control == "signal" else f"stop_{turn}",
                 im.features, im.edges, plans, sdc_index, im.conflicts, lights)


def _junction_extras(rng: np.random.Generator, im: IntersectionMap, plans: list[Plan]) -> None:
    """Parked cars on the arms' parking lanes and pedestrians on sidewalks and crosswalks."""
    w, big = im.lane_w, im.arm_length
    for arm in range(4):
        e, n = arm_axes(arm)
        lanes = frozenset(im.in_lanes[arm] + im.out_lanes[arm])
        if im.park_w > 0:
            for side in (1, -1):
                y = side * (im.n_lanes[arm] * w + 0.5 * im.park_w)
                r = im.junction_r[arm] + 12.0 + _u(rng, 0, 8)
                while r < big - 10:
                    size = vehicle_size(rng, 0.03)
                    if rng.random() < 0.5:
                        direction = -e if side > 0 else e
                        c = (r + size[0] / 2) * e + y * n
                        path = Path.from_xy(np.stack([c - 5 * direction, c + 5 * direction]))
                        plans.append(Plan(ObjectType.VEHICLE, size, path, 5.0, mode="static", order=FIRST))
                    r += size[0] + _u(rng, 1.0, 10.0)
        side_y = im.half_width[arm] + 2.5
        if im.crosswalk_r[arm] and rng.random() < 0.5:
            r = im.crosswalk_r[arm]
            sgn = 1 if rng.random() < 0.5 else -1
            a, b = r * e - sgn * side_y * n, r * e + sgn * side_y * n
            plans.append(Plan(ObjectType.PEDESTRIAN, ped_size(rng), Path.from_xy(densify(np.stack([a, b]), 1.0)),
                              0.0, 0.0, _u(rng, 1.0, 1.6), mode="walk", tags=lanes, order=FIRST,
                              walk_start=int(rng.integers(0, 60)), role="ped", sensor_range_m=60.0))
        for _ in range(int(rng.poisson(0.6))):
            sgn = 1 if rng.random() < 0.5 else -1
            r0 = _u(rng, im.junction_r[arm] + 6.0, big - 40.0)
            r1 = r0 + (1 if rng.random() < 0.5 else -1) * _u(rng, 10, 30)
            r1 = max(r1, im.junction_r[arm] + 6.0)
            y = sgn * (side_y + _u(rng, -0.7, 0.7))
            walking = rng.random() < 0.8
            path = Path.from_xy(densify(np.stack([r0 * e + y * n, r1 * e + y * n]), 1.0))
            plans.append(Plan(ObjectType.PEDESTRIAN, ped_size(rng), path, 0.0, 0.0, _u(rng, 0.8, 1.6) if walking else 0.0,
                              mode="walk" if walking else "static", order=FIRST, sensor_range_m=60.0))


def _lights(im: IntersectionMap, states: np.ndarray) -> TrafficLights:
    """Signal states on every connector, with the stop point on its incoming lane."""
    lane_ids, stops, road = [], [], []
    for m in im.movements:
        e, n = arm_axes(m.arm)
        lane_ids.append(m.connector)
        xy, _ = m.path.at(np.array(m.s_stop))
        stops.append(xy)
        road.append(m.arm % 2)
    t, num = NUM_STEPS, len(lane_ids)
    return TrafficLights(lane_id=np.tile(np.array(lane_ids, np.int64), (t, 1)),
                         state=states[np.array(road)].T.astype(np.int8).copy(),
                         stop_xy=np.tile(np.array(stops), (t, 1, 1)), valid=np.ones((t, num), bool))
