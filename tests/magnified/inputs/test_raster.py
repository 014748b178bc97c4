"""BEV raster pixels: roadgraph in R at known columns, ego trail in G, agents in B, rotation, frames."""
import dataclasses

import numpy as np
import pytest

from magnified.config import RasterConfig
from magnified.inputs.raster import BOX_VALUE, CROSSWALK_VALUE, ROAD_VALUES, PixelMap, render, render_batch
from magnified.types.roadgraph import FeatureKind, MapFeature, Roadgraph
from tests.fixtures import AgentSpec, straight_road_scene

CFG = RasterConfig(raster_px=128, meters_per_px=0.5, history_steps=10)
LANE_VALUE = dict(ROAD_VALUES)[FeatureKind.LANE]
EDGE_VALUE = dict(ROAD_VALUES)[FeatureKind.ROAD_EDGE]


def _line(y: float, x0: float = -100.0, x1: float = 100.0) -> np.ndarray:
    xs = np.linspace(x0, x1, 201)
    return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1)  # (201, 3)


def single_lane_scene(lane_y: float, edge_y: float | None = None, **kwargs):
    """The fixture road replaced by one lane centre at y = lane_y (and an edge at edge_y)."""
    scene = straight_road_scene(**kwargs)
    feats = [MapFeature(id=1, kind=FeatureKind.LANE, points=_line(lane_y))]
    if edge_y is not None:
        feats.append(MapFeature(id=2, kind=FeatureKind.ROAD_EDGE, points=_line(edge_y)))
    return dataclasses.replace(scene, roadgraph=Roadgraph(tuple(feats)))


def test_lane_at_known_offset_lights_known_red_pixels():
    # cv2 pixel-centre column of the ego is 63.5; y = +5.25 m (left) -> 63.5 - 10.5 = column 53;
    # y = -3.75 m (right) -> 63.5 + 7.5 = column 71.
    img = render(single_lane_scene(5.25, edge_y=-3.75), CFG)
    red = img[..., 0]
    assert np.all(red[:, 53] == LANE_VALUE) and np.all(red[:, 71] == EDGE_VALUE)
    others = np.ones(128, bool)
    others[[53, 71]] = False
    assert np.all(red[:, others] == 0)


def test_crosswalk_polygon_is_filled():
    scene = single_lane_scene(20.0)
    square = np.array([[9.75, -2.25, 0.0], [9.75, 2.25, 0.0], [14.75, 2.25, 0.0], [14.75, -2.25, 0.0]])
    cross = MapFeature(id=5, kind=FeatureKind.CROSSWALK, points=square)
    red = render(dataclasses.replace(scene, roadgraph=Roadgraph(scene.roadgraph.features + (cross,))), CFG)[..., 0]
    # x in [9.75, 14.75] m -> rows 34-44; y in [-2.25, 2.25] m -> columns 59-68 (edges inclusive)
    assert np.all(red[36:42, 61:67] == CROSSWALK_VALUE) and red[50, 63] == 0 and red[39, 75] == 0


def test_ego_trail_in_green_ends_at_centre():
    img = render(single_lane_scene(20.0, ego_speed=10.0), CFG)  # 10 m of history = 20 px below the centre
    green = img[..., 1]
    assert green[63, 63] == BOX_VALUE and green[64, 64] == BOX_VALUE  # the ego box covers the centre
    trail = green[69:84, 63:65].max(axis=1)  # below the box (rows 59-68), to 1 s back (row 83.5)
    assert np.all(trail > 0) and np.all(trail < BOX_VALUE)
    assert trail[0] > trail[-1]  # brighter towards the present
    assert np.all(green[86:] == 0) and np.all(green[:57] == 0)
    assert np.all(img[..., 2] == 0)  # no other agents


def test_agent_ahead_in_blue_above_centre():
    scene = single_lane_scene(20.0, agents=(AgentSpec(x=15.0, y=0.0, speed=5.0),))
    blue = render(scene, CFG)[..., 2]
    rows, cols = np.nonzero(blue)
    assert rows.size and rows.max() < 64  # all above the centre row
    assert blue[int(63.5 - 30)][63] == BOX_VALUE  # the box centre, 15 m = 30 px ahead
    assert 0 < blue[41, 63:65].max() < BOX_VALUE  # its trail: 5 m/s over 1 s = 10 px behind
    assert set(np.unique(cols)) <= {60, 61, 62, 63, 64, 65, 66, 67}
    assert np.all(render(scene, CFG)[..., 1][:50] == 0)  # the ego is not drawn in B's place


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a > 0, b > 0).sum() / max(np.logical_or(a > 0, b > 0).sum(), 1))


def test_rotated_scene_rotates_the_image():
    scene = straight_road_scene(num_lanes=3)
    base = render(scene, CFG)[..., 0]
    # Turn the SDC 90 degrees left of the road: the road's +x now points to the image's right.
    heading = scene.tracks.heading.copy()
    heading[scene.sdc_index, scene.current_time_index] = np.pi / 2
    turned = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, heading=heading))
    rotated = render(turned, CFG)[..., 0]
    assert _iou(rotated, np.rot90(base, k=-1)) > 0.9  # a clockwise quarter turn of the original
    assert _iou(rotated, base) < 0.2


def test_same_image_in_any_frame():
    agents = (AgentSpec(x=12.0, y=3.7, speed=4.0, heading=0.2), AgentSpec(x=-8.0, y=0.0, speed=12.0))
    road = render(straight_road_scene(agents=agents), CFG)
    for scene in (straight_road_scene(agents=agents, yaw=2.0, origin=(1000.0, -500.0)),
                  straight_road_scene(agents=agents, yaw=-0.7).in_ego_frame()):
        img = render(scene, CFG)
        assert np.mean(img != road) < 0.002  # a handful of pixels may round the other way


def test_pixel_map_and_view_culling():
    to_px = PixelMap(straight_road_scene().ego_frame(), CFG)
    np.testing.assert_allclose(to_px(np.array([0.0, 0.0])), [63.5, 63.5])
    np.testing.assert_allclose(to_px(np.array([[10.0, 0.0], [0.0, 10.0]])), [[63.5, 43.5], [43.5, 63.5]])
    # Features far outside the view, even absurdly far, draw nothing and overflow nothing.
    scene = single_lane_scene(5.25)
    far = MapFeature(id=9, kind=FeatureKind.ROAD_EDGE, points=_line(1e9, 1e9, 2e9))
    far_scene = dataclasses.replace(scene, roadgraph=Roadgraph(scene.roadgraph.features + (far,)))
    np.testing.assert_array_equal(render(far_scene, CFG), render(scene, CFG))


def test_blackout_batch_and_paper_size():
    scene = straight_road_scene(agents=(AgentSpec(x=15.0, y=0.0),))
    assert not render(scene, dataclasses.replace(CFG, blackout=True)).any()
    batch = render_batch([scene, scene], CFG)
    assert batch.shape == (2, 128, 128, 3) and batch.dtype == np.uint8
    big = render(scene, RasterConfig(raster_px=1064, meters_per_px=0.1))
    assert big.shape == (1064, 1064, 3) and all(big[..., c].any() for c in range(3))
    assert render_batch([], CFG).shape == (0, 128, 128, 3)


@pytest.mark.parametrize("fraction,row", [(0.5, 63.5), (0.75, 95.5)])
def test_ego_forward_fraction_moves_the_ego(fraction, row):
    to_px = PixelMap(straight_road_scene().ego_frame(), dataclasses.replace(CFG, ego_forward_fraction=fraction))
    assert to_px(np.array([0.0, 0.0]))[1] == row
