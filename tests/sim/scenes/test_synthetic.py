"""Synthetic scene generator: determinism, layout coverage, WOMD shape, and an SDC log that shapely finds clear and on-road."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import shapely

from magnified.types.roadgraph import FeatureKind
from magnified.types.scene import ObjectType, Scene
from sim.scenes.synthetic.generate import (LAYOUTS, SDC_CLEARANCE_M, SDC_EDGE_MARGIN_M, generate_scene, generate_scenes, layout_of,
                           register_layout)
from sim.scenes.womd import decode_scene, encode_scene

NUM_CHECKED = 40  # scenes checked against shapely (10 of each layout)


@functools.cache
def checked_scenes() -> tuple[Scene, ...]:
    return tuple(generate_scenes(NUM_CHECKED, seed=7))


# ----------------------------------------------------------------------------- shapely references


def shapely_boxes(x, y, heading, length, width) -> np.ndarray:
    """shapely Polygons (N,) of oriented boxes, built from the box's own axes (not magnified.metrics.geometry)."""
    c, s = np.cos(heading), np.sin(heading)
    fwd = np.stack([c, s], -1) * (np.asarray(length)[..., None] / 2)
    left = np.stack([-s, c], -1) * (np.asarray(width)[..., None] / 2)
    centre = np.stack([x, y], -1)
    ring = np.stack([centre + fwd + left, centre - fwd + left, centre - fwd - left, centre + fwd - left], -2)
    return shapely.polygons(ring)


def shapely_signed_distance(points: np.ndarray, scene: Scene) -> np.ndarray:
    """Signed distance (P,) of points (P, 2) to the nearest road edge, positive off-road (right of the edge).

    Nearest edge by shapely distance; the side from the nearest segment's direction, or, when the nearest
    point is a shared vertex, from the bisector of the two segments' left normals.
    """
    edges = [f.points[:, :2] for f in scene.roadgraph.of_kind(FeatureKind.ROAD_EDGE)]
    lines = np.array([shapely.LineString(e) for e in edges])
    pts = shapely.points(points)
    dist = shapely.distance(pts[:, None], lines[None, :])  # (P, E)
    k = dist.argmin(axis=1)
    out = np.empty(len(points))
    for i, (p, e) in enumerate(zip(points, k)):
        coords = edges[e]
        seg = np.diff(coords, axis=0)
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        along = shapely.line_locate_point(lines[e], pts[i])
        j = int(np.clip(np.searchsorted(cum, along) - 1, 0, len(seg) - 1))
        normal = lambda v: np.array([-v[1], v[0]]) / np.hypot(*v)  # noqa: E731  (left normal)
        at_start, at_end = abs(along - cum[j]) < 1e-7, abs(along - cum[j + 1]) < 1e-7
        if at_start and j > 0:
            n, v = normal(seg[j - 1]) + normal(seg[j]), coords[j]
        elif at_end and j + 1 < len(seg):
            n, v = normal(seg[j]) + normal(seg[j + 1]), coords[j + 1]
        else:
            n, v = normal(seg[j]), coords[j]
        left = float(np.dot(n, p - v)) > 0
        out[i] = -dist[i, e] if left else dist[i, e]
    return out


def sdc_corners(scene: Scene) -> np.ndarray:
    tr, a = scene.tracks, scene.sdc_index
    boxes = shapely_boxes(tr.x[a], tr.y[a], tr.heading[a], tr.length[a], tr.width[a])
    return np.concatenate([shapely.get_coordinates(b)[:4] for b in boxes])  # (T*4, 2)


# ----------------------------------------------------------------------------- tests


def test_reference_signed_distance_sign_convention():
    """The reference itself: lane centres are on the road, points 3 m beyond an edge's right are not."""
    for scene in checked_scenes()[:4]:
        lane_pts = np.concatenate([f.points[2:-2:7, :2] for f in scene.roadgraph.of_kind(FeatureKind.LANE)])
        assert np.all(shapely_signed_distance(lane_pts, scene) < 0), scene.scenario_id
        edge = scene.roadgraph.of_kind(FeatureKind.ROAD_EDGE)[0].points[:, :2]
        mid = len(edge) // 2
        d = edge[mid + 1] - edge[mid]
        right = 0.5 * (edge[mid] + edge[mid + 1]) + 0.6 * np.array([d[1], -d[0]]) / np.hypot(*d)
        assert shapely_signed_distance(right[None], scene)[0] > 0, scene.scenario_id


def test_sdc_log_is_on_road_at_every_step():
    for scene in checked_scenes():
        sd = shapely_signed_distance(sdc_corners(scene), scene)
        worst = sd.max()
        assert worst < 0, f"{scene.scenario_id}: SDC corner off-road by {worst:.3f} m"
        assert worst <= -SDC_EDGE_MARGIN_M + 1e-6, f"{scene.scenario_id}: SDC corner only {-worst:.3f} m inside"


def test_sdc_log_never_overlaps_another_agent():
    for scene in checked_scenes():
        tr, a = scene.tracks, scene.sdc_index
        ego = shapely_boxes(tr.x[a], tr.y[a], tr.heading[a], tr.length[a], tr.width[a])  # (T,)
        for j in range(tr.num_objects):
            if j == a or not tr.valid[j].any():
                continue
            t = np.flatnonzero(tr.valid[j])
            other = shapely_boxes(tr.x[j, t], tr.y[j, t], tr.heading[j, t], tr.length[j, t], tr.width[j, t])
            assert not np.any(shapely.intersects(ego[t], other)), f"{scene.scenario_id}: SDC overlaps track {j}"
            gap = shapely.distance(ego[t], other).min()
            assert gap >= SDC_CLEARANCE_M - 1e-6, f"{scene.scenario_id}: SDC within {gap:.3f} m of track {j}"


def test_same_seed_same_bytes_and_different_seed_differs():
    first = [encode_scene(s) for s in generate_scenes(6, seed=11)]
    again = [encode_scene(s) for s in generate_scenes(6, seed=11)]
    other = [encode_scene(s) for s in generate_scenes(6, seed=12)]
    assert first == again
    assert all(a != b for a, b in zip(first, other))
    s11, s12 = generate_scene(11, 1), generate_scene(12, 1)
    assert not np.allclose(s11.tracks.xy[s11.sdc_index], s12.tracks.xy[s12.sdc_index])
    assert encode_scene(generate_scene(11, 4)) == first[4]  # any scene can be rebuilt on its own


def test_every_layout_appears_and_scenes_have_womd_shape():
    scenes = checked_scenes()
    assert {layout_of(s) for s in scenes} == set(LAYOUTS) == {"straight", "curve", "merge", "intersection"}
    kinds = {FeatureKind.LANE, FeatureKind.ROAD_LINE, FeatureKind.ROAD_EDGE}
    for s in scenes:
        tr = s.tracks
        assert s.num_steps == 91 and s.current_time_index == 10
        np.testing.assert_array_equal(s.timestamps_s, np.arange(91) / 10.0)
        assert tr.valid[s.sdc_index].all()
        assert kinds <= {f.kind for f in s.roadgraph.features}
        assert s.tracks_to_predict[0][0] == s.sdc_index and int(tr.ids[s.sdc_index]) in s.objects_of_interest
        assert all(tr.valid[i, s.current_time_index] for i, _ in s.tracks_to_predict)
        lanes = s.roadgraph.of_kind(FeatureKind.LANE)
        assert any(f.exit_lanes for f in lanes) and any(f.entry_lanes for f in lanes)
        step = np.hypot(*np.diff(lanes[0].points[:, :2], axis=0).T)
        assert step.max() <= 1.0 + 1e-6
    junctions = [s for s in scenes if layout_of(s) == "intersection"]
    assert any(s.roadgraph.of_kind(FeatureKind.CROSSWALK) for s in junctions)
    assert any(s.roadgraph.of_kind(FeatureKind.STOP_SIGN) for s in junctions)
    assert any(s.traffic_lights is not None for s in junctions)
    assert any(f.left_neighbors for s in scenes for f in s.roadgraph.of_kind(FeatureKind.LANE))
    types = {int(t) for s in scenes for t in s.tracks.object_type}
    assert {ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST} <= types
    assert any(not s.tracks.valid.all() for s in scenes)


def test_velocities_match_positions_and_headings_follow_motion():
    for s in checked_scenes()[:12]:
        tr = s.tracks
        for a in range(tr.num_objects):
            ok = tr.valid[a, :-2] & tr.valid[a, 1:-1] & tr.valid[a, 2:]  # central differences inside valid runs
            if not ok.any():
                continue
            vx = (tr.x[a, 2:] - tr.x[a, :-2]) / 0.2
            vy = (tr.y[a, 2:] - tr.y[a, :-2]) / 0.2
            np.testing.assert_allclose(tr.vx[a, 1:-1][ok], vx[ok], atol=1e-3)
            np.testing.assert_allclose(tr.vy[a, 1:-1][ok], vy[ok], atol=1e-3)
            moving = ok & (np.hypot(vx, vy) > 1.0)
            dh = np.angle(np.exp(1j * (np.arctan2(vy, vx) - tr.heading[a, 1:-1])))
            assert np.all(np.abs(dh[moving]) < 0.1), (s.scenario_id, a)


def test_sdc_speeds_vary_and_constant_velocity_is_often_wrong():
    """Stops, starts and fast cruising all occur, and in many scenes the 8 s future is not constant-velocity."""
    t0 = 10
    speeds, cv_err = [], []
    for s in checked_scenes():
        tr, a = s.tracks, s.sdc_index
        sp = np.hypot(tr.vx[a], tr.vy[a])
        speeds.append((sp[t0], sp[-1], sp.max()))
        xy = tr.xy[a]
        v = np.array([tr.vx[a, t0], tr.vy[a, t0]])
        cv = xy[t0] + v * (np.arange(1, 81) * 0.1)[:, None]
        cv_err.append(np.linalg.norm(cv - xy[t0 + 1:t0 + 81], axis=1).mean())
    speeds, cv_err = np.array(speeds), np.array(cv_err)
    assert (speeds[:, 0] < 0.5).any()  # some start stopped
    assert ((speeds[:, 0] > 3.0) & (speeds[:, 1] < 0.5)).any()  # some come to a stop
    assert speeds[:, 2].max() > 20.0 and speeds[:, 2].max() < 30.0
    assert np.mean(cv_err > 2.0) >= 0.4, f"constant velocity is within 2 m ADE@8s in {np.mean(cv_err <= 2.0):.0%} of scenes"


def test_round_trip_through_womd_bytes():
    s = checked_scenes()[3]
    back = decode_scene(encode_scene(s))
    assert back.scenario_id == s.scenario_id and back.sdc_index == s.sdc_index
    np.testing.assert_array_equal(back.tracks.x, s.tracks.x)
    assert len(back.roadgraph.features) == len(s.roadgraph.features)


def test_layout_registry_rejects_duplicates_and_unknown_names():
    with pytest.raises(ValueError, match="already registered"):
        register_layout("straight", LAYOUTS["straight"])
    with pytest.raises(ValueError, match="unknown layout"):
        generate_scene(0, 0, layout="roundabout")
    for name in LAYOUTS:
        assert layout_of(generate_scene(3, 5, layout=name)) == name
