"""Fixture builders: small WOMD-shaped Scenes with known answers (overlap step, off-road step) for tests."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from magnified.types.route import with_route
from magnified.types.roadgraph import FeatureKind, LaneType, MapFeature, RoadEdgeType, Roadgraph, TrafficLights
from magnified.types.frame import Frame
from magnified.types.scene import ObjectType, Scene, Tracks

NUM_STEPS = 91  # WOMD: 9.1 s at 10 Hz
CURRENT = 10  # WOMD current_time_index
DT = 0.1  # [s]
EGO_LENGTH = 4.8  # [m]
EGO_WIDTH = 2.0  # [m]
BROKEN_WHITE = 1  # WOMD RoadLine type TYPE_BROKEN_SINGLE_WHITE


@dataclass(frozen=True)
class AgentSpec:
    """Another road user moving at constant velocity along `heading`.

    x, y [m] at the current time (t0), in road coordinates (road along +x, lane 0 at y = 0);
    heading [rad]; speed [m/s]; length, width [m]; valid for time indices [valid_from, valid_to).
    `path` (T, 2) [m], if given, replaces the constant-velocity positions (heading stays fixed).
    """

    x: float
    y: float
    heading: float = 0.0
    speed: float = 0.0
    length: float = 4.5
    width: float = 2.0
    valid_from: int = 0
    valid_to: int = NUM_STEPS
    object_type: ObjectType = ObjectType.VEHICLE
    path: np.ndarray | None = None


def _times() -> np.ndarray:
    return (np.arange(NUM_STEPS) - CURRENT) * DT  # (T,) [s], 0 at t0


def _polyline(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([np.asarray(xy, np.float64), np.zeros((len(xy), 1))], axis=1)  # (N, 3)


def _line(x0: float, x1: float, y: float, spacing: float) -> np.ndarray:
    n = max(2, int(round(abs(x1 - x0) / spacing)) + 1)
    return np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1)  # (n, 2)


def _tracks(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray, valid: np.ndarray,
            object_type: np.ndarray) -> Tracks:
    """Tracks (A, T) from xy (A, T, 2), heading (A, T); velocities by finite differences."""
    v = np.gradient(xy, DT, axis=1)  # (A, T, 2)
    a, t = valid.shape
    return Tracks(x=xy[..., 0].copy(), y=xy[..., 1].copy(), z=np.zeros((a, t)), heading=heading.astype(np.float32),
                  vx=v[..., 0].astype(np.float32), vy=v[..., 1].astype(np.float32),
                  length=np.broadcast_to(length[:, None], (a, t)).astype(np.float32),
                  width=np.broadcast_to(width[:, None], (a, t)).astype(np.float32),
                  height=np.full((a, t), 1.6, np.float32), valid=valid.copy(), object_type=object_type.astype(np.int8),
                  ids=np.arange(100, 100 + a, dtype=np.int64))


def _road(num_lanes: int, lane_width: float, start_x: float, end_x: float, spacing: float,
          end_cap: bool) -> list[MapFeature]:
    y_right, y_left = -0.5 * lane_width, (num_lanes - 0.5) * lane_width
    feats = []
    for i in range(num_lanes):
        feats.append(MapFeature(id=1 + i, kind=FeatureKind.LANE, subtype=int(LaneType.SURFACE_STREET),
                                points=_polyline(_line(start_x, end_x, i * lane_width, spacing)), speed_limit_mph=35.0,
                                left_neighbors=(2 + i,) if i + 1 < num_lanes else (),
                                right_neighbors=(i,) if i > 0 else ()))
    for i in range(num_lanes - 1):
        feats.append(MapFeature(id=100 + i, kind=FeatureKind.ROAD_LINE, subtype=BROKEN_WHITE,
                                points=_polyline(_line(start_x, end_x, (i + 0.5) * lane_width, spacing))))
    right = _line(start_x, end_x, y_right, spacing)  # along +x: the road (+y side) is on its left
    left = _line(end_x, start_x, y_left, spacing)  # along -x: the road (-y side) is on its left
    if end_cap:
        # One U-shaped edge: right side, across the road's end (along +y), back along the left side.
        cap = np.stack([np.full(3, end_x), np.linspace(y_right, y_left, 3)], axis=1)
        edges = [np.concatenate([right, cap[1:-1], left])]
    else:
        edges = [right, left]
    for j, e in enumerate(edges):
        feats.append(MapFeature(id=200 + j, kind=FeatureKind.ROAD_EDGE, subtype=int(RoadEdgeType.BOUNDARY),
                                points=_polyline(e)))
    return feats


def straight_road_scene(num_lanes: int = 2, lane_width: float = 3.7, length_m: float = 200.0, ego_speed: float = 10.0,
                        agents: Sequence[AgentSpec] = (), ego_xy: np.ndarray | None = None, start_x: float = -50.0,
                        road_end_x: float | None = None, point_spacing_m: float = 1.0, yaw: float = 0.0,
                        origin: tuple[float, float] = (0.0, 0.0), scenario_id: str = "straight") -> Scene:
    """A straight road along +x with the SDC (track 0) in lane 0, driving at `ego_speed` [m/s].

    Lane i's centre is y = i * lane_width; road lines lie between lanes; the road edges run at
    y = -lane_width/2 (along +x) and y = (num_lanes - 1/2) * lane_width (along -x), so the road is
    on the LEFT of each edge (WOMD's convention). The road spans x in [start_x, start_x + length_m],
    or ends at `road_end_x` with an edge across it there. The SDC is at (0, 0) at t0 unless `ego_xy`
    (T, 2) gives its whole log. The road coordinates are then rotated by `yaw` and shifted to
    `origin` to give world coordinates (default: identity). 91 steps, current_time_index 10.
    """
    end_x = start_x + length_m if road_end_x is None else road_end_x
    t = _times()
    if ego_xy is None:
        ego_xy = np.stack([ego_speed * t, np.zeros_like(t)], axis=1)  # (T, 2)
    ego_xy = np.asarray(ego_xy, np.float64)
    step = np.diff(ego_xy, axis=0)
    step = np.concatenate([step, step[-1:]])  # (T, 2) towards the next position; the last step repeats
    moving = np.linalg.norm(step, axis=1) > 1e-6
    last = np.maximum.accumulate(np.where(moving, np.arange(NUM_STEPS), -1))  # hold the heading while stopped
    ego_heading = np.where(last >= 0, np.arctan2(step[np.maximum(last, 0), 1], step[np.maximum(last, 0), 0]), 0.0)
    xy = [ego_xy]
    heading = [ego_heading]
    for a in agents:
        d = np.array([np.cos(a.heading), np.sin(a.heading)])
        xy.append(np.array([a.x, a.y]) + a.speed * t[:, None] * d if a.path is None else np.asarray(a.path, np.float64))
        heading.append(np.full(NUM_STEPS, a.heading))
    valid = np.ones((1 + len(agents), NUM_STEPS), bool)
    for i, a in enumerate(agents):
        valid[1 + i] = (np.arange(NUM_STEPS) >= a.valid_from) & (np.arange(NUM_STEPS) < a.valid_to)
    tracks = _tracks(np.stack(xy), np.stack(heading), np.array([EGO_LENGTH] + [a.length for a in agents]),
                     np.array([EGO_WIDTH] + [a.width for a in agents]), valid,
                     np.array([ObjectType.VEHICLE] + [a.object_type for a in agents]))
    scene = Scene(scenario_id=scenario_id, timestamps_s=np.arange(NUM_STEPS) * DT, current_time_index=CURRENT,
                  sdc_index=0, tracks=tracks,
                  roadgraph=Roadgraph(tuple(_road(num_lanes, lane_width, start_x, end_x, point_spacing_m,
                                                  road_end_x is not None))),
                  traffic_lights=TrafficLights.empty(NUM_STEPS))
    if yaw != 0.0 or tuple(origin) != (0.0, 0.0):
        # Road coordinates -> world: express the scene in the frame whose world pose is the inverse.
        road = Frame((float(origin[0]), float(origin[1])), float(yaw))
        o = road.rotation.T @ (-np.asarray(road.origin_xy))
        scene = scene.in_frame(Frame((float(o[0]), float(o[1])), -float(yaw)))
        scene = dataclasses.replace(scene, frame=Frame())
    scene = with_route(scene)
    scene.validate()
    return scene


def scene_with_overlap_at(t: int = 3, ego_speed: float = 10.0, agent_length: float = 4.5, agent_width: float = 2.0,
                          **kwargs) -> Scene:
    """A parked car ahead in the SDC's lane, placed so the SDC's log (constant velocity) first
    overlaps it at future step t >= 1, i.e. time index current_time_index + t, which is index
    t - 1 of the (T,) per-step metric arrays. At step t - 1 the bumpers are 0.5 * ego_speed * 0.1 m apart."""
    if t < 1 or ego_speed <= 0:
        raise ValueError("scene_with_overlap_at needs t >= 1 and ego_speed > 0")
    rear = ego_speed * (t - 0.5) * DT + EGO_LENGTH / 2  # [m] the parked car's rear bumper
    agent = AgentSpec(x=rear + agent_length / 2, y=0.0, length=agent_length, width=agent_width)
    return straight_road_scene(ego_speed=ego_speed, agents=(agent,), scenario_id=f"overlap_at_{t}", **kwargs)


def scene_offroad_at(t: int = 5, ego_speed: float = 10.0, **kwargs) -> Scene:
    """A road that ends (an edge across it) so the SDC's log first has a corner off-road at future
    step t >= 1 (per-step index t - 1); at step t - 1 its front is 0.5 * ego_speed * 0.1 m short."""
    if t < 1 or ego_speed <= 0:
        raise ValueError("scene_offroad_at needs t >= 1 and ego_speed > 0")
    end = ego_speed * (t - 0.5) * DT + EGO_LENGTH / 2
    return straight_road_scene(ego_speed=ego_speed, road_end_x=end, scenario_id=f"offroad_at_{t}", **kwargs)


def braking_profile(speed: float, brake_at_s: float, decel: float) -> np.ndarray:
    """Distance travelled (T,) [m] relative to t0 by a car at `speed` that brakes at `decel`
    [m/s^2] from `brake_at_s` [s after t0] until it stops."""
    t = _times()
    tb = np.maximum(t - brake_at_s, 0.0)
    tb = np.minimum(tb, speed / decel)
    return speed * np.minimum(t, brake_at_s) + speed * tb - 0.5 * decel * tb**2


def lead_braking_scene(gap_m: float = 20.0, speed: float = 10.0, brake_at_s: float = 1.0, decel: float = 4.0,
                       reaction_s: float = 0.5, **kwargs) -> Scene:
    """A lead car `gap_m` ahead (centre to centre) in the SDC's lane, both at `speed`; the lead
    brakes at `decel` from `brake_at_s` to a stop, and the logged SDC brakes the same way
    `reaction_s` later, so the log never overlaps (for the defaults) but a constant-velocity
    plan runs into the stopped lead."""
    ego_x = braking_profile(speed, brake_at_s + reaction_s, decel)
    lead_x = gap_m + braking_profile(speed, brake_at_s, decel)
    path = np.stack([lead_x, np.zeros_like(lead_x)], axis=1)  # (T, 2) road coordinates
    return straight_road_scene(ego_speed=speed, ego_xy=np.stack([ego_x, np.zeros_like(ego_x)], 1),
                               agents=(AgentSpec(x=gap_m, y=0.0, path=path),), scenario_id="lead_braking", **kwargs)


# ----------------------------------------------------------------------------- plans


def logged_plan(scene: Scene, num_steps: int = 80) -> np.ndarray:
    """The SDC's logged future (num_steps, 2) [m] at 10 Hz in its ego frame at t0."""
    ego = scene.in_ego_frame()
    return ego.sdc_xy[ego.current_time_index + 1: ego.current_time_index + 1 + num_steps]


def constant_velocity_plan(scene: Scene, num_steps: int = 80) -> np.ndarray:
    """The SDC holding its t0 speed straight ahead: (num_steps, 2) [m] at 10 Hz in its ego frame."""
    v = float(scene.tracks.speed[scene.sdc_index, scene.current_time_index])
    k = np.arange(1, num_steps + 1) * DT
    return np.stack([v * k, np.zeros_like(k)], axis=1)


# ----------------------------------------------------------------------------- drivable areas


def convex_polygon(rng: np.random.Generator, num_points: int, radius: float) -> np.ndarray:
    """Vertices (n, 2) [m] of a random convex polygon around the origin, counter-clockwise
    (written as road edges in order, the polygon's inside is on their left: the road)."""
    import shapely  # noqa: PLC0415 - only the cross-check tests need it

    angles = rng.uniform(0, 2 * np.pi, num_points)
    pts = np.stack([np.cos(angles), np.sin(angles)], 1) * radius * rng.uniform(0.6, 1.4, (1, 2))
    hull = shapely.geometry.polygon.orient(shapely.convex_hull(shapely.multipoints(pts)), 1)
    return np.asarray(shapely.get_coordinates(hull.exterior))[:-1]


def ring_segments(vertices: np.ndarray) -> np.ndarray:
    """The closed ring through vertices (n, 2) as (n, 2, 2) segments, in vertex order."""
    return np.stack([vertices, np.roll(vertices, -1, axis=0)], axis=1)


# ----------------------------------------------------------------------------- eval directories


EVAL_KEYS = ("ade_3s", "ade_5s", "ade_8s", "fde_3s", "fde_5s", "fde_8s", "overlap_rate", "overlap_count", "offroad_rate",
        "route_progress", "kinematic_infeasibility_rate", "parse_failure_rate")


def metric_record(overlap=0, offroad=0, ade=1.0, **values) -> dict:
    """A metric_record-shaped dict (each key and `<key>_valid`); a value of None is written invalid."""
    rec = {k: 0.0 for k in EVAL_KEYS}
    rec.update({"ade_3s": 0.4 * ade, "ade_5s": 0.7 * ade, "ade_8s": ade, "fde_3s": 0.8 * ade, "fde_5s": 1.4 * ade,
                "fde_8s": 2.0 * ade, "overlap_rate": float(overlap), "overlap_count": 3.0 * overlap,
                "offroad_rate": float(offroad), "route_progress": 1.0})
    rec.update(values)
    out = {}
    for k in EVAL_KEYS:
        out[k], out[k + "_valid"] = (0.0, False) if rec[k] is None else (float(rec[k]), True)
    return out


def scene_line(i, open_loop, closed_loop=None, time_index=10, scenario_id=None, samples=None) -> dict:
    line = {"index": i, "scenario_id": scenario_id or f"scene-{i:04d}", "num_replans": 9, "open_loop": open_loop,
            "closed_loop": closed_loop, "first_overlap_step": None, "first_offroad_step": None}
    if time_index is not None:
        line["time_index"] = time_index
    if samples is not None:
        line["samples"] = samples
    return line


def write_eval(directory, lines, num_scenes=None):
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "metrics.json").write_text(json.dumps({"num_scenes": len(lines) if num_scenes is None else num_scenes,
                                                        "open_loop": {}, "closed_loop": {}}))
    (directory / "per_scene.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return directory


def eval_lines(overlap, offroad=None, ade=None, closed=True, **kw):
    n = len(overlap)
    offroad = np.zeros(n) if offroad is None else offroad
    ade = np.ones(n) if ade is None else ade
    out = []
    for i in range(n):
        rec = metric_record(overlap[i], offroad[i], float(ade[i]))
        out.append(scene_line(i, rec, metric_record(overlap[i], offroad[i], 2 * float(ade[i])) if closed else None, **kw))
    return out


def costed_rollout(version: int, group: int, overlap: bool, offroad: bool = False, reward: float = 0.0):
    """A rollout of policy `version` in group `group` (< 0: no group id) whose last waypoint overlaps or not."""
    from magnified.io.rollout_example import example_rollout

    r = example_rollout(version * 100 + abs(group), policy_version=version, num_agents=2)
    counts = np.zeros_like(r.overlap_counts)
    counts[-1] = int(overlap)
    rewards = np.zeros_like(r.token_rewards)
    rewards[-1] = reward
    return dataclasses.replace(r, group_id=f"v{version}g{group}" if group >= 0 else "", overlap_counts=counts,
                               offroad=np.full_like(r.offroad, offroad), token_rewards=rewards)


def write_archive(run_dir, rollouts):
    """A real MCAP archive of `rollouts` in run_dir/rollouts; returns that directory."""
    from magnified.io.archive import ArchiveWriter

    with ArchiveWriter(run_dir, {"rl": {}}, run="fixture") as w:
        w.write(rollouts)
    return run_dir / "rollouts"
