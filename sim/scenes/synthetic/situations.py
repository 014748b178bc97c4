"""Synthetic road scenes: straight, curved and merging roads with the SDC in a situation (braking lead, cut-in, ...)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from magnified.types.scene import ObjectType
from sim.scenes.synthetic.paths import Path, densify
from sim.scenes.synthetic.roads import RampSpec, RoadMap, RoadSpec, build_road
from sim.scenes.synthetic.traffic import (DT, FIRST, Draft, Driver, Plan, _u, cyclist_size, driver, ped_size, sdc_size,
                                   vehicle_size)


# ----------------------------------------------------------------------------- reference-line roads


@dataclass
class RoadScene:
    """Working state while a road draft is populated."""

    rng: np.random.Generator
    rm: RoadMap
    plans: list[Plan]
    sdc_lane: str
    sdc_u: float  # SDC centre station at t = 0 [m]
    v_sdc: float  # SDC speed at t = 0 [m/s]
    horizon_m: float  # how far ahead of the SDC traffic is spawned [m]
    exclusions: list[tuple[str, float, float]] = field(default_factory=list)  # (lane, u_lo, u_hi)

    def progress(self, lane: str, u: float) -> float:
        ln = self.rm.lanes[lane]
        return u if ln.direction > 0 else self.rm.grid[-1] - u

    def vehicle(self, lane: str, u: float, v: float, v_des: float, to_lane: str | None = None,
                u_change: float = 0.0, change_m: float = 40.0, size=None, role: str = "", **kw) -> Plan:
        path = self.rm.lane_path(lane, to_lane, u_change, change_m)
        size = size or vehicle_size(self.rng)
        tags = frozenset({lane} | ({to_lane} if to_lane else set()) | ({f"fwd{self.rm.spec.n_fwd - 1}"} if lane == "ramp" else set()))
        plan = Plan(ObjectType.VEHICLE, size, path, path.s_at_station(u), v, v_des, tags=tags,
                    order=-self.progress(lane, u), driver=kw.pop("drv", None) or driver(self.rng), role=role, **kw)
        self.plans.append(plan)
        return plan

    def exclude(self, lane: str, u_a: float, u_b: float) -> None:
        self.exclusions.append((lane, min(u_a, u_b), max(u_a, u_b)))


def _road_spec(rng: np.random.Generator, layout: str) -> RoadSpec:
    kind = "freeway" if layout == "merge" or rng.random() < 0.3 else ("narrow" if rng.random() < 0.3 else "urban")
    side_kinds = ("parking", "bike", "shoulder")
    if kind == "freeway":
        spec = RoadSpec((), int(rng.integers(2, 5)), 0, _u(rng, 3.5, 3.8), "shoulder", _u(rng, 0.8, 2.5),
                        median_w=_u(rng, 0.8, 1.5), speed_mps=_u(rng, 22.0, 28.0), freeway=True, sidewalks=False)
    elif kind == "urban":
        sf = side_kinds[int(rng.choice(3, p=[0.35, 0.35, 0.3]))]
        sb = side_kinds[int(rng.choice(3, p=[0.4, 0.0, 0.6]))]
        width = {"parking": (2.2, 2.6), "bike": (1.5, 1.9), "shoulder": (0.3, 1.0)}
        spec = RoadSpec((), int(rng.integers(1, 3)), int(rng.integers(1, 3)), _u(rng, 3.2, 3.7), sf, _u(rng, *width[sf]),
                        sb, _u(rng, *width[sb]), speed_mps=_u(rng, 10.0, 17.0))
    else:  # narrow: tight lanes, little room at the sides
        sf = "parking" if rng.random() < 0.3 else "shoulder"
        spec = RoadSpec((), 1, int(rng.random() < 0.7), _u(rng, 2.8, 3.1), sf,
                        _u(rng, 2.1, 2.3) if sf == "parking" else _u(rng, 0.3, 0.6), "shoulder", _u(rng, 0.3, 0.6),
                        median_w=0.5, speed_mps=_u(rng, 7.0, 12.0))
    return spec


def _plan_pieces(rng: np.random.Generator, layout: str, spec: RoadSpec, curve_at: float, total: float) -> tuple:
    """Curvature pieces: straight for `straight`/`merge` (with a faint bend sometimes), one or two bends for `curve`."""
    if layout != "curve":
        k = rng.uniform(-1 / 3000, 1 / 3000) if rng.random() < 0.3 else 0.0
        return ((total, k, k),)
    reach = max(spec.n_fwd * spec.lane_w + spec.side_fwd_w, spec.n_back * spec.lane_w + spec.side_back_w) + 4.0
    tight = not spec.freeway and rng.random() < 0.45
    r_min = 2.2 * reach
    radius = max(r_min, _u(rng, 18, 35) if tight else (_u(rng, 150, 600) if spec.freeway else _u(rng, 40, 200)))
    pieces, used = [(curve_at, 0.0, 0.0)], curve_at
    for bend in range(2 if rng.random() < 0.3 else 1):
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if bend:
            sign = -pieces[-2][1] / abs(pieces[-2][1]) if pieces[-2][1] else sign
        kappa = sign / radius
        angle = math.radians(_u(rng, 60, 150) if tight else _u(rng, 20, 90))
        ramp_m = _u(rng, 10, 30) if tight else _u(rng, 20, 60)
        arc_m = max(5.0, angle * radius - ramp_m)
        pieces += [(ramp_m, 0.0, kappa), (arc_m, kappa, kappa), (ramp_m, kappa, 0.0)]
        used += 2 * ramp_m + arc_m
        if bend == 0:
            gap = _u(rng, 10, 40)
            pieces.append((gap, 0.0, 0.0))
            used += gap
    pieces.append((max(30.0, total - used), 0.0, 0.0))
    return tuple(pieces)


SITUATIONS: dict[str, tuple[Callable, Callable[[RoadSpec, str], bool], float]] = {}


def situation(name: str, applies: Callable[[RoadSpec, str], bool], weight: float):
    """Register a road situation: fn(scene) adds the SDC's key agents; applies(spec, layout) -> bool."""
    def deco(fn):
        if name in SITUATIONS:
            raise ValueError(f"duplicate situation {name!r}")
        SITUATIONS[name] = (fn, applies, weight)
        return fn
    return deco


def _adjacent(spec: RoadSpec, lane: str, rng: np.random.Generator) -> str | None:
    k = int(lane[3:]) if lane.startswith("fwd") else -1
    options = [f"fwd{j}" for j in (k - 1, k + 1) if 0 <= j < spec.n_fwd]
    return options[int(rng.integers(len(options)))] if options and k >= 0 else None


@situation("cruise", lambda spec, layout: True, 0.8)
def _cruise(sc: RoadScene) -> None:
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - sc.v_sdc, sc.sdc_u + 2.0 * sc.v_sdc + 15)


@situation("follow", lambda spec, layout: True, 1.0)
def _follow(sc: RoadScene) -> None:
    rng = sc.rng
    v = sc.v_sdc * _u(rng, 0.6, 1.05)
    u = sc.sdc_u + sc.v_sdc * _u(rng, 1.2, 2.5) + _u(rng, 10, 18)
    kw = dict(brake_at=int(rng.integers(20, 60)), brake_decel=_u(rng, 0.8, 2.0), brake_to=v * _u(rng, 0.4, 0.8)) \
        if rng.random() < 0.5 else {}
    sc.vehicle(sc.sdc_lane, u, v, v * _u(rng, 0.9, 1.15), role="lead", **kw)
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - sc.v_sdc, u + 1.5 * v + 15)


@situation("lead_brake", lambda spec, layout: True, 1.2)
def _lead_brake(sc: RoadScene) -> None:
    rng = sc.rng
    v = sc.v_sdc * _u(rng, 0.85, 1.05)
    u = sc.sdc_u + sc.v_sdc * _u(rng, 1.4, 2.2) + _u(rng, 8, 14)
    to = 0.0 if rng.random() < 0.5 else v * _u(rng, 0.1, 0.5)
    sc.vehicle(sc.sdc_lane, u, v, v, role="lead", brake_at=int(rng.integers(4, 45)), brake_decel=_u(rng, 3.0, 6.0),
               brake_to=to)
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - sc.v_sdc, u + 1.5 * v + 15)


@situation("cut_in", lambda spec, layout: spec.n_fwd >= 2, 1.1)
def _cut_in(sc: RoadScene) -> None:
    rng = sc.rng
    side = _adjacent(sc.rm.spec, sc.sdc_lane, rng)
    v_c = max(2.0, sc.v_sdc * _u(rng, 0.7, 1.0))
    t_lc, d_lc = _u(rng, 1.5, 4.0), _u(rng, 2.0, 3.5)
    change_m = max(15.0, v_c * d_lc)
    gap = _u(rng, 8, 16) + 5.0 + sc.v_sdc * 0.4
    u_c = sc.sdc_u + max(0.0, sc.v_sdc - v_c) * (t_lc + d_lc) + gap
    u_change = u_c + v_c * t_lc
    sc.vehicle(side, u_c, v_c, v_c * _u(rng, 0.95, 1.1), to_lane=sc.sdc_lane, u_change=u_change, change_m=change_m,
               role="cut_in")
    sc.exclude(side, u_c - 25 - v_c, u_c + v_c * 2 + 20)
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - sc.v_sdc, u_change + change_m + v_c * 2 + 15)


@situation("stop_and_go", lambda spec, layout: True, 0.9)
def _stop_and_go(sc: RoadScene) -> None:
    rng = sc.rng
    sc.plans[0].v_init = 0.0
    go = int(rng.integers(12, 45))
    n = int(rng.integers(0, 4))
    u_rear = sc.sdc_u + sc.plans[0].length / 2 + sc.plans[0].driver.s0 + _u(rng, 0.0, 0.8)
    if n == 0:
        sc.plans[0].hold_until = go
    for i in range(n):
        size = vehicle_size(rng)
        u = u_rear + size[0] / 2
        d = driver(rng)
        sc.vehicle(sc.sdc_lane, u, 0.0, sc.rm.lanes[sc.sdc_lane].speed_mps * _u(rng, 0.7, 1.0), size=size,
                   role="lead" if i == 0 else "", hold_until=go + 5 * i if i == n - 1 else -1, drv=d)
        u_rear = u + size[0] / 2 + _u(rng, 2.0, 3.5)
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12, u_rear + 30)


@situation("queue_stop", lambda spec, layout: True, 0.9)
def _queue_stop(sc: RoadScene) -> None:
    rng = sc.rng
    v = sc.v_sdc
    u_rear = sc.sdc_u + sc.plans[0].length / 2 + v * v / (2 * _u(rng, 1.5, 3.0)) + _u(rng, 10, 25)
    for i in range(int(rng.integers(1, 4))):
        size = vehicle_size(rng)
        sc.vehicle(sc.sdc_lane, u_rear + size[0] / 2, 0.0, 0.0, size=size, mode="static", role="lead" if i == 0 else "")
        sc.plans[-1].order = FIRST
        u_rear += size[0] + _u(rng, 2.0, 4.0)
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - v, u_rear + 40 + 2 * v)


@situation("lane_change", lambda spec, layout: spec.n_fwd >= 2, 0.9)
def _lane_change(sc: RoadScene) -> None:
    rng = sc.rng
    target = _adjacent(sc.rm.spec, sc.sdc_lane, rng)
    v = sc.v_sdc
    u_lc = sc.sdc_u + max(v, 3.0) * _u(rng, 1.2, 3.5)
    change_m = max(25.0, v * _u(rng, 3.0, 5.0))
    sdc = sc.plans[0]
    sc.plans[0] = dataclasses.replace(sdc, path=sc.rm.lane_path(sc.sdc_lane, target, u_lc, change_m),
                                      tags=sdc.tags | {target})
    sc.plans[0].s_init = sc.plans[0].path.s_at_station(sc.sdc_u)
    sc.exclude(target, sc.sdc_u - 20 - 2.5 * v, u_lc + change_m + 1.5 * v + 10)
    if rng.random() < 0.5:  # a slow lead that motivates the change
        u = sc.sdc_u + v * 1.5 + 12
        sc.vehicle(sc.sdc_lane, u, 0.6 * v, 0.6 * v, role="lead")
        sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - v, u + 10 + v)
    else:
        sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - v, sc.sdc_u + 2 * v + 15)


@situation("ped_crossing", lambda spec, layout: spec.sidewalks and spec.n_fwd + spec.n_back <= 3, 0.8)
def _ped_crossing(sc: RoadScene) -> None:
    rng = sc.rng
    rm, sdc = sc.rm, sc.plans[0]
    u_cw = rm.spec.crosswalk_u
    d_from, d_to = rm.sidewalks if rng.random() < 0.5 else rm.sidewalks[::-1]
    v_p = _u(rng, 1.1, 1.6)
    path = Path.from_xy(densify(rm.ref.point(np.array([u_cw, u_cw]), np.array([d_from, d_to])), 1.0))
    d_lane = float(rm.lanes[sc.sdc_lane].d[0])
    walk_m = max(0.0, abs(d_from - d_lane) - sdc.width / 2 - 1.0)
    t_arrive = max(0.0, (u_cw - sc.sdc_u - sdc.length / 2 - 3.0) / max(sc.v_sdc, 1.0))
    start = int(max(0.0, t_arrive - _u(rng, 2.5, 4.5) - walk_m / v_p) / DT)
    tags = frozenset(rm.lanes)
    sc.plans.append(Plan(ObjectType.PEDESTRIAN, ped_size(rng), path, 0.0, 0.0, v_p, mode="walk", tags=tags,
                         order=FIRST, walk_start=start, role="ped"))
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - sc.v_sdc, sc.sdc_u + 2 * sc.v_sdc + 15)


@situation("ramp_merge", lambda spec, layout: layout == "merge", 2.0)
def _ramp_merge(sc: RoadScene) -> None:  # the SDC itself merges; set up by _road_draft
    sc.exclude("ramp", sc.sdc_u - 12 - sc.v_sdc, sc.sdc_u + 2 * sc.v_sdc + 15)


@situation("merge_ahead", lambda spec, layout: layout == "merge", 2.0)
def _merge_ahead(sc: RoadScene) -> None:
    rng = sc.rng
    r = sc.rm.spec.ramp
    v_r = sc.v_sdc * _u(rng, 0.7, 0.95)
    t_m = _u(rng, 3.0, 6.0)
    u_merge = r.u_taper0 + _u(rng, 0.3, 0.8) * r.taper_m
    u_r = max(15.0, u_merge - v_r * t_m)
    sc.vehicle("ramp", u_r, v_r, v_r * _u(rng, 1.0, 1.1), role="merge")
    sc.exclude("ramp", u_r - 20 - v_r, u_r + 20 + v_r)
    sc.exclude(sc.sdc_lane, sc.sdc_u - 12 - sc.v_sdc, sc.sdc_u + 2 * sc.v_sdc + 15)


def _fill_road(sc: RoadScene) -> None:
    """Background traffic on every lane, parked cars, sidewalk pedestrians and cyclists."""
    rng, rm = sc.rng, sc.rm
    spacing = _u(rng, 15.0, 60.0)  # mean free gap [m]: dense to sparse traffic
    lo, hi = max(sc.sdc_u - 80.0, 10.0), min(sc.sdc_u + sc.horizon_m, float(rm.grid[-1]) - 40.0)
    n_fwd = rm.spec.n_fwd
    for key, lane in rm.lanes.items():
        if key == "bike":
            continue
        top = hi if key != "ramp" else min(hi, rm.spec.ramp.u_taper0 - 10)
        flow = lane.speed_mps * _u(rng, 0.6, 1.0)
        span = (max(lo, 5.0), min(top, rm.grid[-1] - 25.0))
        if span[1] <= span[0]:
            continue
        prog = span[1] - _u(rng, 0, spacing)  # progress-ordered placement, front first
        while prog > span[0]:
            size = vehicle_size(rng)
            v = flow * _u(rng, 0.85, 1.1)
            u = prog if lane.direction > 0 else span[0] + span[1] - prog
            ext = size[0] / 2 + 2.0
            if not any(k == key and a - ext <= u <= b + ext for k, a, b in sc.exclusions):
                kw = {}
                if key.startswith("fwd") and n_fwd >= 2 and rng.random() < 0.12:
                    target = _adjacent(rm.spec, key, rng)
                    if target != sc.sdc_lane:
                        kw = dict(to_lane=target, u_change=u + v * _u(rng, 1.0, 6.0), change_m=max(20.0, v * 3.0))
                sc.vehicle(key, u, v, v * _u(rng, 1.0, 1.15), size=size, **kw)
            prog -= size[0] + 2.5 + v * _u(rng, 1.0, 2.0) + rng.exponential(spacing)
    for d, direction in rm.parking:  # parked cars along the kerb, static for the whole log
        u = lo + _u(rng, 0, 10)
        occupancy = _u(rng, 0.3, 0.9)
        while u < hi:
            size = vehicle_size(rng, truck_p=0.03)
            if rng.random() < occupancy:  # u is the rear of the slot
                c = u + size[0] / 2
                path = rm.offset_path(d - direction * _u(rng, 0.0, 0.15), c - 5.0 * direction, c + 5.0 * direction)
                sc.plans.append(Plan(ObjectType.VEHICLE, size, path, 5.0, mode="static", order=FIRST))
            u += size[0] + _u(rng, 1.0, 8.0)
    for _ in range(int(rng.poisson(2.0)) if rm.sidewalks else 0):
        d = rm.sidewalks[int(rng.integers(2))] + _u(rng, -0.7, 0.7)
        u0 = _u(rng, lo, hi)
        u1 = u0 + (1 if rng.random() < 0.5 else -1) * 30.0
        walking = rng.random() < 0.8
        sc.plans.append(Plan(ObjectType.PEDESTRIAN, ped_size(rng), rm.offset_path(d, u0, u1), 0.0, 0.0,
                             _u(rng, 0.8, 1.6) if walking else 0.0, mode="walk" if walking else "static",
                             order=FIRST, sensor_range_m=_u(rng, 40, 60)))
    if "bike" in rm.lanes:
        for _ in range(1 + int(rng.poisson(1.0))):
            v = _u(rng, 3.5, 7.0)
            drv = Driver(a_max=1.0, b=2.0, b_max=5.0, headway=1.0, s0=1.5, a_lat=2.0)
            plan = sc.vehicle("bike", _u(rng, lo, hi), v, v, size=cyclist_size(rng), drv=drv)
            plan.object_type = ObjectType.CYCLIST


def road_draft(rng: np.random.Generator, layout: str) -> Draft:
    """A straight, curved or merging road with the SDC in one of the road situations."""
    spec = _road_spec(rng, layout)
    names = [n for n, (_, applies, _) in SITUATIONS.items() if applies(spec, layout)]
    weights = np.array([SITUATIONS[n][2] for n in names])
    name = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    v_des = min(27.0, spec.speed_mps * _u(rng, 0.8, 1.05))
    v_init = v_des * _u(rng, 0.5, 1.0)
    sdc_u = _u(rng, 70.0, 100.0)
    horizon = 70.0 + 5.0 * v_des  # background traffic is spawned this far ahead of the SDC [m]
    lane = f"fwd{int(rng.integers(spec.n_fwd))}"
    if layout == "merge":
        if name == "ramp_merge":  # slower on the ramp, speeding up along the acceleration lane
            v_init = min(v_init, _u(rng, 11.0, 18.0))
            lane, u_gore = "ramp", sdc_u + v_init * _u(rng, 0.3, 2.5)
        else:
            u_gore = sdc_u + _u(rng, -40.0, 80.0)
            if name == "merge_ahead":
                lane, u_gore = f"fwd{spec.n_fwd - 1}", sdc_u + _u(rng, 10.0, 60.0)
        spec = dataclasses.replace(spec, ramp=RampSpec(float(round(max(u_gore, 60.0))), _u(rng, 8.0, 14.0),
                                                       float(round(_u(rng, 60.0, 150.0))), float(round(_u(rng, 50.0, 80.0)))))
    if name == "ped_crossing":
        spec = dataclasses.replace(spec, crosswalk_u=sdc_u + max(v_init, 4.0) * _u(rng, 3.0, 5.0) + 12.0)
    total = sdc_u + v_des * 9.1 + 130.0
    if spec.ramp is not None:
        total = max(total, spec.ramp.u_taper1 + 60.0)
    spec = dataclasses.replace(spec, pieces=_plan_pieces(rng, layout, spec, sdc_u + v_init * _u(rng, 0.0, 4.0), total))
    rm = build_road(spec)
    path = rm.lane_path(lane)
    size = sdc_size(rng)
    tags = frozenset({lane} | ({f"fwd{spec.n_fwd - 1}"} if lane == "ramp" else set()))
    sdc = Plan(ObjectType.VEHICLE, size, path, path.s_at_station(sdc_u), v_init, v_des, tags=tags,
               order=-sdc_u, driver=driver(rng, sdc=True), role="sdc")
    sc = RoadScene(rng, rm, [sdc], lane, sdc_u, v_init, horizon)
    SITUATIONS[name][0](sc)
    sc.exclude(lane, sdc_u - size[0] - 8.0, sdc_u + size[0] + 8.0)
    _fill_road(sc)
    return Draft(layout, name, rm.features, rm.edges, sc.plans, 0)
