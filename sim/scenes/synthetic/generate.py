"""Synthetic WOMD-format scenes: a layout registry, deterministic per-seed generation, and checked SDC logs.

Every scene has 91 steps at 10 Hz with current_time_index 10. The SDC's logged 9.1 s never comes within
SDC_CLEARANCE_M of another valid agent's box and keeps every box corner SDC_EDGE_MARGIN_M inside the road
edges; a draft that breaks either is rejected and redrawn from the next deterministic attempt.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Iterator

import numpy as np

from magnified.types.frame import Frame, wrap_angle
from magnified.types.roadgraph import MapFeature, Roadgraph, TrafficLights
from magnified.types.scene import Scene, Tracks
from sim.scenes.synthetic.intersection import intersection_draft
from sim.scenes.synthetic.situations import road_draft
from sim.scenes.synthetic.traffic import (DT, NUM_STEPS, SDC_CLEARANCE_M, SDC_EDGE_MARGIN_M, Draft, agent_corners,
                                   overlap_matrix, sdc_on_road, sdc_overlaps, simulate)

CURRENT_TIME_INDEX = 10
MAX_ATTEMPTS = 40
MAX_PREDICT = 4  # other agents listed in tracks_to_predict, besides the SDC
WORLD_OFFSET_M = 2000.0  # scenes are placed at a random pose within this distance of the world origin [m]

__all__ = ["LAYOUTS", "SDC_CLEARANCE_M", "SDC_EDGE_MARGIN_M", "generate_scene", "generate_scenes", "layout_of",
           "register_layout"]

LAYOUTS: dict[str, Callable[[np.random.Generator], Draft]] = {}


def register_layout(name: str, build: Callable[[np.random.Generator], Draft]) -> None:
    """Add a layout: build(rng) -> Draft. Names are unique."""
    if name in LAYOUTS:
        raise ValueError(f"layout {name!r} is already registered")
    LAYOUTS[name] = build


register_layout("straight", lambda rng: road_draft(rng, "straight"))
register_layout("curve", lambda rng: road_draft(rng, "curve"))
register_layout("merge", lambda rng: road_draft(rng, "merge"))
register_layout("intersection", lambda rng: intersection_draft(rng, "intersection"))


def generate_scene(rng_or_seed: np.random.Generator | int, index: int, layout: str | None = None) -> Scene:
    """Scene number `index` of a seed, in the world frame. Layouts cycle with the index unless `layout` is given.

    With an int seed the scene depends only on (seed, index, layout), so any scene can be rebuilt alone;
    with a Generator, draws come from it in sequence.
    """
    names = list(LAYOUTS)
    name = layout if layout is not None else names[index % len(names)]
    if name not in LAYOUTS:
        raise ValueError(f"unknown layout {name!r} (known: {', '.join(names)})")
    own = isinstance(rng_or_seed, np.random.Generator)
    tag = "rng" if own else f"s{int(rng_or_seed)}"
    for attempt in range(MAX_ATTEMPTS):
        rng = rng_or_seed if own else np.random.default_rng([int(rng_or_seed) % 2**64, int(index), attempt])
        draft = LAYOUTS[name](rng)
        scene = assemble(rng, draft, f"syn-{draft.layout}-{draft.situation}-{tag}-{int(index):06d}")
        if scene is not None:
            return scene
    raise RuntimeError(f"no valid {name!r} scene for index {index} in {MAX_ATTEMPTS} attempts")


def generate_scenes(num_scenes: int, seed: int) -> Iterator[Scene]:
    """Scenes 0..num_scenes-1 of `seed` (deterministic: the same seed gives the same scenes)."""
    for index in range(num_scenes):
        yield generate_scene(seed, index)


def assemble(rng: np.random.Generator, draft: Draft, scenario_id: str) -> Scene | None:
    """Simulate a draft and build its Scene, or None when the SDC's log breaks the clearance or road rules."""
    plans, sdc = draft.plans, draft.sdc
    motions, order = simulate(plans, draft.conflicts)
    xy = np.stack([m.xy for m in motions])  # (A, T, 2)
    heading = np.stack([m.heading for m in motions])  # (A, T)
    s = np.stack([m.s for m in motions])  # (A, T)
    sizes = np.array([p.size for p in plans])  # (A, 3)
    if s[sdc, -1] > plans[sdc].path.length - 15.0:
        return None  # the SDC ran out of mapped road
    if not sdc_on_road(xy[sdc], heading[sdc], sizes[sdc], draft.edges):
        return None

    # Visibility: agents are tracked within their sensor range of the SDC, and until they leave the map.
    dist = np.linalg.norm(xy - xy[sdc], axis=-1)  # (A, T)
    rng_m = np.array([p.sensor_range_m for p in plans])[:, None] * rng.uniform(0.85, 1.0, (len(plans), 1))
    valid = dist < rng_m
    lengths = np.array([p.path.length for p in plans])[:, None]
    moving = np.array([p.mode != "static" for p in plans])[:, None]
    valid &= ~(moving & (s >= lengths - 0.5))
    holes = rng.random(len(plans)) < 0.08
    for a in np.flatnonzero(holes):
        t0 = int(rng.integers(0, NUM_STEPS - 5))
        valid[a, t0:t0 + int(rng.integers(3, 15))] = False
    valid[sdc] = True

    # The SDC must clear everyone it was supposed to react to; agents that failed to react to it go.
    rank = np.empty(len(plans), np.int64)
    rank[order] = np.arange(len(plans))
    hits = sdc_overlaps(xy, heading, sizes[:, :2], valid, sdc)
    if np.any(hits & (rank < rank[sdc])):
        return None
    keep = ~hits & valid.any(axis=1)
    clash = overlap_matrix(agent_corners(xy, heading, sizes[:, :2]), valid)
    kept: list[int] = []
    for i in order:
        if keep[i] and not clash[i, kept].any():
            kept.append(i)
    idx = np.array(sorted(kept))
    idx = idx[rng.permutation(len(idx))]  # the SDC sits at a random row, as in WOMD
    return _scene(rng, draft, scenario_id, idx, xy, heading, sizes, valid)


def _scene(rng: np.random.Generator, draft: Draft, scenario_id: str, idx: np.ndarray, xy: np.ndarray,
           heading: np.ndarray, sizes: np.ndarray, valid: np.ndarray) -> Scene:
    """The Scene of the kept agents `idx`, moved to a random world pose."""
    plans = [draft.plans[i] for i in idx]
    xy, heading, sizes, valid = xy[idx], heading[idx], sizes[idx], valid[idx]
    sdc = int(np.flatnonzero(idx == draft.sdc)[0])
    vel = np.gradient(xy, DT, axis=1)  # (A, T, 2) finite differences at 10 Hz
    pose = Frame((float(rng.uniform(-WORLD_OFFSET_M, WORLD_OFFSET_M)), float(rng.uniform(-WORLD_OFFSET_M, WORLD_OFFSET_M))),
                 float(rng.uniform(-np.pi, np.pi)))
    wxy = pose.to_world(xy)
    wvel = vel @ pose.rotation.T
    a, t = len(idx), NUM_STEPS
    off = ~valid
    zero = lambda arr: np.where(off, 0.0, arr)  # noqa: E731  (invalid steps carry no data)
    full = lambda col: np.broadcast_to(sizes[:, col:col + 1], (a, t))  # noqa: E731
    tracks = Tracks(
        x=zero(wxy[..., 0]), y=zero(wxy[..., 1]), z=zero(full(2) / 2),
        heading=zero(wrap_angle(heading + pose.yaw)).astype(np.float32),
        vx=zero(wvel[..., 0]).astype(np.float32), vy=zero(wvel[..., 1]).astype(np.float32),
        length=zero(full(0)).astype(np.float32), width=zero(full(1)).astype(np.float32),
        height=zero(full(2)).astype(np.float32), valid=valid.copy(),
        object_type=np.array([int(p.object_type) for p in plans], np.int8),
        ids=(int(rng.integers(1, 5000)) + rng.permutation(a)).astype(np.int64),
    )
    features = tuple(_to_world(f, pose) for f in draft.features)
    lights = draft.lights
    if lights is not None:
        lights = TrafficLights(lights.lane_id, lights.state, pose.to_world(lights.stop_xy), lights.valid)
    predict, interest = _interesting(plans, xy, valid, sdc)
    scene = Scene(scenario_id=scenario_id, timestamps_s=np.arange(NUM_STEPS) / 10.0,
                  current_time_index=CURRENT_TIME_INDEX, sdc_index=sdc, tracks=tracks,
                  roadgraph=Roadgraph(features), traffic_lights=lights,
                  objects_of_interest=tuple(int(tracks.ids[i]) for i in interest),
                  tracks_to_predict=tuple((int(i), 2 if plans[i].role else 1) for i in predict))
    scene.validate()
    return scene


def _to_world(f: MapFeature, pose: Frame) -> MapFeature:
    points = f.points.copy()
    points[:, :2] = pose.to_world(f.points[:, :2])
    return dataclasses.replace(f, points=points)


def _interesting(plans, xy: np.ndarray, valid: np.ndarray, sdc: int) -> tuple[list[int], list[int]]:
    """tracks_to_predict rows (the SDC, then up to MAX_PREDICT others) and objects_of_interest rows."""
    t0 = CURRENT_TIME_INDEX
    d = np.linalg.norm(xy[:, t0] - xy[sdc, t0], axis=-1)
    observed = valid[:, t0] & (valid[:, t0 + 1:].mean(axis=1) >= 0.8) & (d < 50.0)
    cands = [i for i in np.argsort(d, kind="stable") if i != sdc and observed[i] and plans[i].mode != "static"]
    cands.sort(key=lambda i: (plans[i].role == "", d[i]))
    interest = [sdc] + [i for i in cands if plans[i].role][:2]
    return [sdc] + cands[:MAX_PREDICT], interest


def layout_of(scene: Scene) -> str:
    """The layout name a generated scene's id carries."""
    return scene.scenario_id.split("-")[1]

