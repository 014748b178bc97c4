"""Tests for magnified.metrics.geometry: boxes, separating-axis overlap and signed edge distance against shapely."""
import numpy as np
import pytest
import shapely

from magnified.metrics import edges, geometry
from magnified.metrics.edges import EdgeIndex, signed_distance_to_edges
from magnified.metrics.geometry import (box_corners, box_frames, box_gaps, boxes_overlap, frame_rows, frames_overlap,
                                        overlapping_pairs, plan_headings)
from tests.fixtures import convex_polygon, ring_segments


def _polys(corners: np.ndarray) -> np.ndarray:
    return shapely.polygons(corners.reshape(-1, 4, 2))


def _random_boxes(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    return box_corners(rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n), rng.uniform(-np.pi, np.pi, n),
                       rng.uniform(0.3, 6.0, n), rng.uniform(0.2, 3.0, n))  # (n, 4, 2)


def test_box_corners_axis_aligned_and_rotated():
    c = box_corners(1.0, 2.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    r = box_corners(0.0, 0.0, np.pi / 2, 4.0, 2.0)
    np.testing.assert_allclose(r, [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)
    assert box_corners(np.zeros((3, 5)), 0.0, 0.0, 4.0, np.ones(5)).shape == (3, 5, 4, 2)
    assert shapely.polygons(c).area == pytest.approx(8.0)


def test_overlap_matches_shapely_on_random_pairs():
    rng = np.random.default_rng(0)
    n = 3000
    a, b = _random_boxes(rng, n, 4.0), _random_boxes(rng, n, 4.0)
    ours = boxes_overlap(a, b)  # (n,)
    ref = shapely.relate_pattern(_polys(a), _polys(b), "T********")  # interiors intersect
    assert 0.2 * n < ours.sum() < 0.8 * n  # both outcomes well represented
    np.testing.assert_array_equal(ours, ref)


def test_touching_boxes_do_not_overlap():
    a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    assert not boxes_overlap(a, box_corners(4.0, 0.0, 0.0, 4.0, 2.0))  # edge to edge
    assert not boxes_overlap(a, box_corners(4.0, 2.0, 0.0, 4.0, 2.0))  # corner to corner
    assert boxes_overlap(a, box_corners(3.999, 0.0, 0.0, 4.0, 2.0))
    assert boxes_overlap(a, box_corners(0.0, 0.0, 0.0, 1.0, 1.0))  # containment
    assert not boxes_overlap(a, box_corners(0.0, 0.0, 0.0, 0.0, 1.0))  # zero-area box


def test_overlap_broadcasts():
    a = box_corners(np.zeros((2, 1)), 0.0, 0.0, 4.0, 2.0)  # (2, 1, 4, 2)
    b = box_corners(np.array([0.0, 3.0, 10.0]), 0.0, 0.0, 4.0, 2.0)  # (3, 4, 2)
    assert boxes_overlap(a, b).tolist() == [[True, True, False]] * 2


def _brute_pairs(fa: np.ndarray, ga: np.ndarray, fb: np.ndarray, gb: np.ndarray) -> np.ndarray:
    return frames_overlap(fa.T[:, None], fb.T[None]) & (ga[:, None] == gb[None])  # (N, M) every pair tested


@pytest.mark.parametrize("offset", [0.0, 3.0e5])  # far from the origin: float32 y bounds must stay conservative
def test_overlapping_pairs_equals_every_pair_tested(monkeypatch, offset):
    monkeypatch.setattr(geometry, "_CANDIDATE_CHUNK", 64)  # many blocks, and single a's wider than a block
    rng = np.random.default_rng(5)
    for trial in range(20):
        n, m = int(rng.integers(1, 120)), int(rng.integers(1, 150))
        a = _random_boxes(rng, n, 8.0) + offset
        b = _random_boxes(rng, m, 8.0) + offset
        if trial % 4 == 0:
            a[0] = box_corners(offset, offset, 0.3, 40.0, 20.0)  # one huge box: more candidates than a block
        if trial % 5 == 0:
            b[: m // 3] = box_corners(offset, offset, 0.0, 0.0, 1.0)  # zero-area boxes overlap nothing
        groups = np.array([-7, 0, 3, 10**12])[: int(rng.integers(1, 5))]  # sparse ids are renumbered
        ga, gb = rng.choice(groups, n), rng.choice(groups, m)
        fa, fb = frame_rows(a), frame_rows(b)
        ia, ib = overlapping_pairs(fa, ga, fb, gb)
        got = np.zeros((n, m), bool)
        got[ia, ib] = True
        assert len(ia) == got.sum() and (np.diff(ia) >= 0).all()  # each pair once, in order of a
        np.testing.assert_array_equal(got, _brute_pairs(fa, ga, fb, gb))
    empty = overlapping_pairs(np.zeros((6, 0)), np.zeros(0, int), frame_rows(a), gb)
    assert len(empty[0]) == len(empty[1]) == 0


def test_frame_rows_are_box_frames():
    c = _random_boxes(np.random.default_rng(6), 50, 5.0)
    np.testing.assert_array_equal(frame_rows(c).T, box_frames(c))
    f = box_frames(box_corners(0.0, 0.0, 0.0, 0.0, 2.0))
    assert f[4] == 0 and f[5] == 0  # zero-area: no extent


def test_plan_headings_tangent_and_stops():
    xy = np.array([[1, 0], [2, 0], [2, 1], [2, 2], [2, 2], [2, 2]], float)
    h = plan_headings(xy, 0.3)
    np.testing.assert_allclose(h[:2], [0.0, np.arctan2(1, 1)])
    np.testing.assert_allclose(h[2:], np.pi / 2)  # held through the stop at (2, 2)
    still = plan_headings(np.zeros((4, 2)), 0.7)
    np.testing.assert_allclose(still, 0.7)  # never moved: keeps the initial heading
    crawl = np.cumsum(np.full((5, 2), [0.01, 0.0]), axis=0)
    np.testing.assert_allclose(plan_headings(crawl, -1.0), -1.0)  # below 0.05 m per step
    batch = plan_headings(np.stack([xy, xy + 5.0]), np.array([0.3, 0.3]), origin_xy=np.array([[0, 0], [5, 5]]))
    np.testing.assert_allclose(batch[0], batch[1])


def test_signed_distance_matches_shapely_on_convex_polygons():
    rng = np.random.default_rng(1)
    for _ in range(30):
        verts = convex_polygon(rng, int(rng.integers(3, 12)), 10.0)
        poly = shapely.Polygon(verts)
        segs = ring_segments(verts)
        pts = np.concatenate([rng.uniform(-15, 15, (200, 2)),
                              verts[rng.integers(0, len(verts), 200)] + rng.normal(0, 0.3, (200, 2))])
        sd = signed_distance_to_edges(pts, segs)
        np.testing.assert_allclose(np.abs(sd), shapely.distance(poly.exterior, shapely.points(pts)), atol=1e-9)
        np.testing.assert_array_equal(sd > 0, ~shapely.covers(poly, shapely.points(pts)))


def test_sign_is_robust_at_reflex_and_sharp_vertices():
    rng = np.random.default_rng(2)
    for _ in range(30):
        # A star-shaped (non-convex) ring, counter-clockwise: both convex and reflex vertices.
        n = int(rng.integers(5, 14))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(2.0, 10.0, n)
        verts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        poly = shapely.Polygon(verts)
        if not poly.is_valid:
            continue
        pts = np.concatenate([rng.uniform(-12, 12, (300, 2)),
                              verts[rng.integers(0, n, 300)] + rng.normal(0, 0.2, (300, 2))])
        sd = signed_distance_to_edges(pts, ring_segments(verts))
        np.testing.assert_array_equal(sd > 0, ~shapely.covers(poly, shapely.points(pts)))


def test_flipping_edges_flips_sign():
    rng = np.random.default_rng(3)
    verts = convex_polygon(rng, 8, 10.0)
    segs = ring_segments(verts)
    pts = rng.uniform(-15, 15, (500, 2))
    np.testing.assert_allclose(signed_distance_to_edges(pts, segs[:, ::-1]), -signed_distance_to_edges(pts, segs))


def test_cell_path_equals_dense_path():
    rng = np.random.default_rng(4)
    x = np.linspace(-50, 150, 2001)
    lower = np.stack([x, 3 * np.sin(x / 15) - 4], 1)
    upper = np.stack([x[::-1], 3 * np.sin(x[::-1] / 15) + 4], 1)
    long_edges = np.array([[[-40.0, 30.0], [140.0, 90.0]], [[160.0, -80.0], [-60.0, -20.0]]])  # span many cells
    segs = np.concatenate([np.stack([lower[:-1], lower[1:]], 1), np.stack([upper[:-1], upper[1:]], 1), long_edges])
    pts = np.concatenate([np.stack([rng.uniform(-60, 160, 2000), rng.uniform(-12, 12, 2000)], 1),
                          rng.uniform(-300, 300, (100, 2))])  # far points fall back to every segment
    assert len(pts) * len(segs) > edges._BRUTE_FORCE_PAIRS
    fast = signed_distance_to_edges(pts, segs)  # above the dense threshold: cell pruning
    dense = np.concatenate([edges._nearest_signed(pts[i:i + 100], segs) for i in range(0, len(pts), 100)])
    np.testing.assert_array_equal(fast, dense)
    with_nan = signed_distance_to_edges(np.array([[np.nan, 0.0], [0.0, 0.0]]), EdgeIndex(segs))
    assert np.isnan(with_nan[0]) and with_nan[1] == edges._nearest_signed(np.zeros((1, 2)), segs)[0]


def test_signed_distance_shapes_and_errors():
    segs = np.array([[[0.0, 0.0], [10.0, 0.0]]])
    sd = signed_distance_to_edges(np.array([[[5.0, 2.0], [5.0, -3.0]]]), segs)
    np.testing.assert_allclose(sd, [[-2.0, 3.0]])  # left of the edge is the road: negative
    with pytest.raises(ValueError, match="no road-edge segments"):
        signed_distance_to_edges(np.zeros((3, 2)), np.zeros((0, 2, 2)))


def test_box_gaps_bound_the_distance_and_equal_it_for_facing_boxes():
    rng = np.random.default_rng(3)
    ego = _random_boxes(rng, 400, 6.0).reshape(400, 1, 4, 2)  # (K, T = 1, 4, 2)
    agent = _random_boxes(rng, 1, 6.0).reshape(1, 1, 4, 2)  # (A = 1, T = 1, 4, 2)
    gaps = box_gaps(ego, agent, np.ones((1, 1), bool))[:, 0]  # (K,)
    dist = shapely.distance(_polys(ego), _polys(agent)[0])
    assert (gaps <= dist + 1e-9).all()  # the separating axis never overstates the clearance
    np.testing.assert_array_equal(gaps < 0, boxes_overlap(ego[:, 0], agent[0, 0]))
    side = box_corners(np.array([0.0, 0.0, 10.0]), np.array([3.7, -3.7, 0.0]), 0.0, 4.5, 2.0)  # beside, beside, ahead
    ego0 = box_corners(0.0, 0.0, 0.0, 4.5, 2.0)[None, None]  # (1, 1, 4, 2)
    agents = side[:, None]  # (3, 1, 4, 2)
    assert box_gaps(ego0, agents, np.ones((3, 1), bool))[0, 0] == pytest.approx(1.7)  # the nearest: 3.7 - 2 m
    assert box_gaps(ego0, agents, np.array([[False], [False], [True]]))[0, 0] == pytest.approx(5.5)  # ahead: 10 - 4.5
    assert box_gaps(ego0, agents, np.zeros((3, 1), bool))[0, 0] == np.inf  # nothing valid
    assert box_gaps(ego0, np.zeros((0, 1, 4, 2)), np.zeros((0, 1), bool)).shape == (1, 1)
    inside = box_corners(1.0, 0.5, 0.3, 4.5, 2.0)[None, None]
    assert box_gaps(ego0, inside, np.ones((1, 1), bool))[0, 0] < 0  # interpenetrating: minus the depth
