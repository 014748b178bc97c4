"""The SDC route: its logged future projected onto the nearest lane-centre points (docs/design.md)."""
from __future__ import annotations

import dataclasses

import numpy as np

from magnified.types.roadgraph import FeatureKind
from magnified.types.scene import Route, Scene

MAX_PROJECTION_M = 4.0  # [m] farther than this from any lane centre, the logged point itself is used


def build_route(scene: Scene, max_projection_m: float = MAX_PROJECTION_M) -> Route:
    """Route (R, 2) at 10 Hz for every step after the current one, in the scene's frame.

    Each valid future SDC position is replaced by its nearest lane-centre point (WOMD has no
    SDC paths, so the log stands in for a planner's route). Invalid future steps stay invalid.
    Prompts sample this at their own count and interval (see magnified.inputs.prompt).
    """
    t0 = scene.current_time_index
    future = scene.sdc_xy[t0 + 1:]  # (R, 2)
    valid = scene.tracks.valid[scene.sdc_index, t0 + 1:].copy()
    lane_xy, _ = scene.roadgraph.points(FeatureKind.LANE)
    xy = future.copy()
    if len(lane_xy) and valid.any():
        # Only lane points near the future path can be nearest: cull by its bounding box first.
        lo = future[valid].min(0) - max_projection_m
        hi = future[valid].max(0) + max_projection_m
        lane_xy = lane_xy[np.all((lane_xy >= lo) & (lane_xy <= hi), axis=1)]
    if len(lane_xy) and valid.any():
        d2 = ((future[:, None, :] - lane_xy[None, :, :]) ** 2).sum(-1)  # (R, P)
        nearest = d2.argmin(axis=1)
        near_ok = np.sqrt(d2[np.arange(len(future)), nearest]) <= max_projection_m
        xy = np.where(near_ok[:, None], lane_xy[nearest], future)
    xy = np.where(valid[:, None], xy, 0.0)
    return Route(xy=xy, valid=valid)


def with_route(scene: Scene) -> Scene:
    """The scene with its route built (kept if it already has one)."""
    if scene.route is not None:
        return scene
    return dataclasses.replace(scene, route=build_route(scene))


def sample_route(route: Route, num_points: int, interval: int) -> tuple[np.ndarray, np.ndarray]:
    """num_points route points every `interval` steps: (num_points, 2) xy and (num_points,) valid."""
    idx = interval * (np.arange(num_points) + 1) - 1
    ok = idx < len(route.xy)
    idx_c = np.minimum(idx, max(len(route.xy) - 1, 0))
    if len(route.xy) == 0:
        return np.zeros((num_points, 2)), np.zeros(num_points, bool)
    return route.xy[idx_c], ok & route.valid[idx_c]
