"""Bird's-eye-view raster of a scene, ego-centred and heading up: R roadgraph, G ego, B other agents."""
from __future__ import annotations

import cv2
import numpy as np

from magnified.config import RasterConfig
from magnified.types.roadgraph import FeatureKind
from magnified.types.frame import Frame
from magnified.types.scene import Scene

SHIFT = 4  # sub-pixel bits of cv2 drawing: coordinates are passed multiplied by 2**SHIFT
LINE_WIDTH_M = 0.3  # [m] drawn width of map lines and trails (at least 1 px)
MAX_PX = float(2 ** 20)  # [px] coordinates are clipped here so fixed-point values fit int32
# R intensities, drawn in this order so road edges stay on top.
ROAD_VALUES = ((FeatureKind.LANE, 100), (FeatureKind.ROAD_LINE, 170), (FeatureKind.ROAD_EDGE, 255))
CROSSWALK_VALUE = 50
BOX_VALUE = 255  # G / B value of a box at the current time
TRAIL_NEWEST, TRAIL_OLDEST = 180, 60  # G / B trail values: newest segment .. oldest segment


class PixelMap:
    """Scene coordinates [m] -> cv2 pixel coordinates (column, row) for a raster of `cfg`.

    The ego (origin of `ego`) sits at the image's horizontal centre and at ego_forward_fraction of
    its height; its +x points up and its +y left. Pixel (r, c) covers [c, c+1) x [r, r+1) in edge
    coordinates, so cv2's pixel-centre coordinates are those minus 0.5.
    """

    def __init__(self, ego: Frame, cfg: RasterConfig) -> None:
        self.ego = ego
        scale = 1.0 / cfg.meters_per_px  # [px/m]
        self.origin = np.asarray(ego.origin_xy, np.float64)
        # local (x, y) -> (col, row) = (col0 - y*scale, row0 - x*scale), folded with world -> local.
        self.local_matrix = np.array([[0.0, -scale], [-scale, 0.0]])
        self.matrix = ego.rotation @ self.local_matrix  # (2, 2): (xy - origin) @ matrix
        self.offset = np.array([cfg.raster_px / 2.0 - 0.5, cfg.raster_px * cfg.ego_forward_fraction - 0.5])

    def local_to_px(self, local: np.ndarray) -> np.ndarray:
        """(..., 2) ego-frame [m] -> (..., 2) float pixel (col, row)."""
        local = np.asarray(local, np.float64)
        return (local.reshape(-1, 2) @ self.local_matrix + self.offset).reshape(local.shape)

    def px_to_scene(self, px: np.ndarray) -> np.ndarray:
        """(2,) float pixel (col, row) -> (2,) scene-frame [m] (the inverse of __call__)."""
        return np.linalg.solve(self.matrix.T, np.asarray(px, np.float64) - self.offset) + self.origin

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) scene-frame [m] -> (..., 2) float pixel (col, row)."""
        xy = np.asarray(xy, np.float64)
        flat = xy.reshape(-1, 2)  # one (N, 2) @ (2, 2) product, not a batched one
        return ((flat - self.origin) @ self.matrix + self.offset).reshape(xy.shape)


def _fixed(px: np.ndarray) -> np.ndarray:
    """Float pixel coordinates -> int32 fixed point for cv2's `shift` argument."""
    return np.round(np.clip(px, -MAX_PX, MAX_PX) * (1 << SHIFT)).astype(np.int32)


def _in_view(px: np.ndarray, size: int, margin: float) -> np.ndarray:
    """(N, K, 2) pixel shapes -> (N,) bool: whose bounding box meets the image (plus margin)."""
    lo, hi = px[:, 0], px[:, 0]  # (N, 2); pairwise minimum/maximum beat a strided reduce over axis 1
    for k in range(1, px.shape[1]):
        lo, hi = np.minimum(lo, px[:, k]), np.maximum(hi, px[:, k])
    return np.all((hi >= -margin) & (lo <= size + margin), axis=-1)


def _polygons(scene: Scene, kind: FeatureKind) -> list[np.ndarray]:
    """The (N, 2) vertex arrays of a scene's polygon features of `kind` (cached on the roadgraph)."""
    cache = scene.roadgraph.__dict__.setdefault("_raster_polygon_cache", {})
    if kind not in cache:
        cache[kind] = [f.points[:, :2] for f in scene.roadgraph.of_kind(kind) if len(f.points) >= 3]
    return cache[kind]


def _segment_bounds(scene: Scene, kind: FeatureKind) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, 2, 2) segments of `kind`, their (S, 2) midpoints and (S,) half lengths [m] (cached)."""
    cache = scene.roadgraph.__dict__.setdefault("_raster_segment_cache", {})
    if kind not in cache:
        seg = scene.roadgraph.segments(kind)  # (S, 2, 2)
        cache[kind] = (seg, seg.mean(axis=1), 0.5 * np.linalg.norm(seg[:, 1] - seg[:, 0], axis=-1))
    return cache[kind]


def _draw_roadgraph(img: np.ndarray, scene: Scene, to_px: PixelMap, cfg: RasterConfig, line_px: int) -> None:
    size = img.shape[0]
    for poly in _polygons(scene, FeatureKind.CROSSWALK):
        px = to_px(poly)  # (N, 2)
        if _in_view(px[None], size, 0.0)[0]:
            cv2.fillPoly(img, [_fixed(px)], CROSSWALK_VALUE, cv2.LINE_8, SHIFT)
    # Cull in metres first: keep segments whose circle meets the circle around the view.
    centre = to_px.px_to_scene(np.array([size / 2.0 - 0.5, size / 2.0 - 0.5]))  # (2,) the image centre [m]
    radius = (size / np.sqrt(2.0) + line_px) * cfg.meters_per_px  # [m] half the view's diagonal
    for kind, value in ROAD_VALUES:
        segments, mid, half = _segment_bounds(scene, kind)
        if len(segments) == 0:
            continue
        d = mid - centre  # (S, 2)
        near = np.flatnonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= (radius + half) ** 2)
        if near.size:
            cv2.polylines(img, _fixed(to_px(segments[near])), False, value, line_px, cv2.LINE_8, SHIFT)


def _box_corners(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(N, 2) centres [m], (N,) heading [rad], length, width [m] -> (N, 4, 2) corners [m]."""
    c, s = np.cos(heading), np.sin(heading)
    fwd = np.stack([c, s], axis=-1) * (length / 2)[:, None]  # (N, 2)
    left = np.stack([-s, c], axis=-1) * (width / 2)[:, None]  # (N, 2)
    return xy[:, None, :] + np.stack([fwd + left, fwd - left, -fwd - left, -fwd + left], axis=1)


def _draw_trails(img: np.ndarray, px: np.ndarray, valid: np.ndarray, line_px: int) -> None:
    """(N, K, 2) pixel tracks oldest first with (N, K) valid: one polyline batch per time step."""
    steps = px.shape[1] - 1
    fixed = _fixed(px)  # (N, K, 2)
    seg_ok = valid[:, :-1] & valid[:, 1:]  # (N, K-1): segment k joins step k to k+1
    for k in np.flatnonzero(seg_ok.any(axis=0)).tolist():  # the last segment ends at the current time
        value = TRAIL_OLDEST + (TRAIL_NEWEST - TRAIL_OLDEST) * (k + 1) / steps
        cv2.polylines(img, fixed[seg_ok[:, k], k:k + 2], False, int(round(value)), line_px, cv2.LINE_8, SHIFT)


def render(scene: Scene, cfg: RasterConfig) -> np.ndarray:
    """(H, W, 3) uint8 RGB raster of `scene` at its current time, in the SDC's frame (any input frame).

    R: lane centres (100), road lines (170), road edges (255), crosswalks (50, filled).
    G: the SDC's past cfg.history_steps steps as a trail ending at the centre, its box at t0 (255).
    B: every other agent valid at t0 as a box (255), with its trail over the same past.
    """
    size = cfg.raster_px
    if cfg.blackout:
        return np.zeros((size, size, 3), np.uint8)
    to_px = PixelMap(scene.ego_frame(), cfg)
    line_px = max(1, int(round(LINE_WIDTH_M / cfg.meters_per_px)))
    red = np.zeros((size, size), np.uint8)
    green = np.zeros((size, size), np.uint8)
    blue = np.zeros((size, size), np.uint8)
    _draw_roadgraph(red, scene, to_px, cfg, line_px)

    tracks, t0, sdc = scene.tracks, scene.current_time_index, scene.sdc_index
    first = max(0, t0 - cfg.history_steps)
    past_px = to_px(tracks.xy[:, first:t0 + 1])  # (A, K, 2), oldest first
    past_valid = tracks.valid[:, first:t0 + 1]  # (A, K)
    now = tracks.valid[:, t0]
    corners = _box_corners(tracks.xy[:, t0], tracks.heading[:, t0].astype(np.float64),
                           tracks.length[:, t0].astype(np.float64), tracks.width[:, t0].astype(np.float64))
    corners_px = to_px(corners)  # (A, 4, 2)

    is_sdc = np.arange(tracks.num_objects) == sdc
    others = now & ~is_sdc & _in_view(np.concatenate([corners_px, past_px], axis=1), size, line_px)
    if others.any():
        _draw_trails(blue, past_px[others], past_valid[others], line_px)
        cv2.fillPoly(blue, _fixed(corners_px[others]), BOX_VALUE, cv2.LINE_8, SHIFT)
    _draw_trails(green, past_px[is_sdc], past_valid[is_sdc], line_px)
    cv2.fillPoly(green, _fixed(corners_px[is_sdc]), BOX_VALUE, cv2.LINE_8, SHIFT)
    return cv2.merge([red, green, blue])


def render_batch(scenes: list[Scene], cfg: RasterConfig) -> np.ndarray:
    """(B, H, W, 3) uint8: render() of each scene."""
    out = np.zeros((len(scenes), cfg.raster_px, cfg.raster_px, 3), np.uint8)
    for i, scene in enumerate(scenes):
        out[i] = render(scene, cfg)
    return out
