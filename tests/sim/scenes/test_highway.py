"""highway-env adapter: valid Scenes for 4 envs, WOMD-oriented road edges, exact plan tracking, recording."""
import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from magnified.types.roadgraph import FeatureKind, LaneType
from magnified.inputs.codec import upsample
from sim.scenes.highway.adapter import HighwayAdapter, make_env
from sim.scenes.highway.roads import flip, lane_xy
from sim.scenes.highway.recording import record_episode, record_scenes
from sim.scenes.womd import decode_scene, encode_scene

ENVS = ["highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"]
SMALL = {"vehicles_count": 6}  # highway-v0's traffic; the other envs place their own few vehicles


def signed_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Reference: distance to the nearest edge segment, positive on its RIGHT (off-road, WOMD).

    Where several segments are equally near (a shared vertex) the one the point lies farthest
    across decides the side, which is right at corners.
    """
    a, d = segments[None, :, 0], segments[None, :, 1] - segments[None, :, 0]  # (1, S, 2)
    w = points[:, None] - a  # (P, S, 2)
    len2 = (d ** 2).sum(-1)
    u = np.clip((w * d).sum(-1) / len2, 0.0, 1.0)  # (P, S)
    dist = np.linalg.norm(w - u[..., None] * d, axis=-1)  # (P, S)
    cross = (d[..., 0] * w[..., 1] - d[..., 1] * w[..., 0]) / np.sqrt(len2)  # (P, S), > 0 on the left
    best = dist.min(1)
    pick = np.where(dist <= best[:, None] + 1e-7, np.abs(cross), -1.0).argmax(1)
    return np.where(cross[np.arange(len(points)), pick] > 0, -best, best)


def on_some_lane(network, xy_scene: np.ndarray) -> bool:
    """highway-env's own lane geometry (on_lane without its +-5 m slack past the lane ends)."""
    p = flip(xy_scene)
    for lane in network.lanes_list():
        s, r = lane.local_coordinates(p)
        if 0.0 <= s <= lane.length and abs(r) <= lane.width_at(s) / 2:
            return True
    return False


@pytest.fixture(scope="module", params=ENVS)
def adapter(request):
    ad = HighwayAdapter(request.param, seed=3, config_overrides=SMALL)
    yield ad
    ad.close()


def test_live_scene_is_valid_with_map_and_history(adapter):
    scene = adapter.scene()
    scene.validate()
    rg = scene.roadgraph
    lanes = rg.of_kind(FeatureKind.LANE)
    assert lanes and rg.of_kind(FeatureKind.ROAD_EDGE) and rg.of_kind(FeatureKind.ROAD_LINE)
    lane_ids = {f.id for f in lanes}
    for f in lanes:
        assert set(f.entry_lanes + f.exit_lanes + f.left_neighbors + f.right_neighbors) <= lane_ids
        assert np.linalg.norm(np.diff(f.points[:, :2], axis=0), axis=1).max() <= 1.0 + 1e-9
        for e in f.exit_lanes:  # exits are listed back as entries
            assert f.id in rg.by_id[e].entry_lanes
    assert any(f.exit_lanes for f in lanes) or adapter.env_id == "highway-v0"  # one 10 km road there
    assert scene.num_steps == 91 and scene.current_time_index == 10 and scene.sdc_index == 0
    assert scene.tracks.ids[0] == 0
    assert scene.tracks.valid[0, :11].all() and not scene.tracks.valid[:, 11:].any()
    np.testing.assert_allclose(np.diff(scene.timestamps_s), 0.1)
    np.testing.assert_allclose(scene.sdc_xy[10], adapter.ego_pose()[:2])
    assert scene.route is not None and scene.route.valid[:20].all()


def test_lane_geometry_matches_highway_env(adapter):
    rng = np.random.default_rng(1)
    for lane in adapter.env.unwrapped.road.network.lanes_list():
        s = rng.uniform(0.0, min(lane.length, 300.0), 8)
        lat = rng.uniform(-2.0, 2.0, 8)
        own = np.array([lane.position(a, b) for a, b in zip(s, lat)])
        np.testing.assert_allclose(lane_xy(lane, s, lat), own, atol=1e-9)


def test_ids_are_stable_across_steps(adapter):
    before = adapter.scene()
    adapter.step_idm(1)
    after = adapter.scene()
    assert [f.id for f in before.roadgraph.features] == [f.id for f in after.roadgraph.features]
    common, i, j = np.intersect1d(before.tracks.ids, after.tracks.ids, return_indices=True)
    assert len(common) >= 2 and after.tracks.ids[0] == 0
    # Step 10 of the earlier scene is step 9 of the later one: same object, same state.
    np.testing.assert_allclose(before.tracks.xy[i, 10], after.tracks.xy[j, 9])


def test_road_edges_keep_the_road_on_their_left(adapter):
    scene = adapter.scene()
    segs = scene.roadgraph.segments(FeatureKind.ROAD_EDGE)
    ego = scene.sdc_xy[10]
    assert adapter.on_road and signed_distance(ego[None], segs)[0] < 0
    # Cross-check the edges against highway-env's lanes at points around the ego.
    pts = ego + np.random.default_rng(0).uniform(-35.0, 35.0, size=(300, 2))
    sd = signed_distance(pts, segs)
    truth = np.array([on_some_lane(adapter.env.unwrapped.road.network, p) for p in pts])
    clear = np.abs(sd) > 0.25  # not on a seam
    assert truth[clear].any() and (~truth[clear]).any()
    np.testing.assert_array_equal(sd[clear] < 0, truth[clear])


def test_frame_is_right_handed_with_traffic_on_the_right():
    ad = HighwayAdapter("highway-v0", seed=0, config_overrides={"vehicles_count": 2, "lanes_count": 3},
                        warmup_steps=0)
    rg = ad.scene().roadgraph
    # highway-env's lane 2 is its right-most lane (its reward's "right lane"): lowest y here.
    y = {f.id: f.points[0, 1] for f in rg.of_kind(FeatureKind.LANE)}
    assert y[1] > y[2] > y[3]
    assert rg.by_id[1].right_neighbors == (2,) and rg.by_id[2].left_neighbors == (1,)
    assert rg.by_id[1].subtype == LaneType.FREEWAY


@pytest.mark.parametrize("env_id,sim_hz", [(e, 10) for e in ENVS] + [("roundabout-v0", 20)])
def test_plan_is_tracked_under_1cm(env_id, sim_hz):
    ad = HighwayAdapter(env_id, seed=5, config_overrides={**SMALL, "simulation_frequency": sim_hz})
    scene = ad.scene()
    frame = scene.ego_frame()
    plan2 = frame.to_local(scene.route.xy[4:30:5])  # (6, 2) lane-following plan, ego frame, 2 Hz
    result = ad.step_plan(plan2, plan_hz=2.0, num_steps=30)
    expected = frame.to_world(upsample(plan2, 2.0, 10.0))  # (30, 2): the plan's 10 Hz points
    assert np.abs(expected[4::5] - scene.route.xy[4:30:5]).max() < 1e-9
    assert np.abs(result.ego_xy - expected).max() < 0.01
    assert result.on_road.all() and result.on_road.shape == result.crashed.shape == (30,)
    after = ad.scene()
    assert np.abs(after.sdc_xy[:11] - expected[19:30]).max() < 0.01  # the recorded 1 s of history
    with pytest.raises(ValueError, match="num_steps"):
        ad.step_plan(plan2, plan_hz=2.0, num_steps=31)


def _with_follower(gap_m: float, speed_delta: float = 0.0):
    """highway-v0 with an IDM car (no lane changes) gap_m behind the ego in its lane."""
    ad = HighwayAdapter("highway-v0", seed=0, config_overrides={"vehicles_count": 4}, warmup_steps=0)
    road, ego = ad.env.unwrapped.road, ad.ego
    lane = road.network.get_lane(ego.lane_index)
    s = lane.local_coordinates(ego.position)[0] - gap_m
    speed = ego.speed + speed_delta
    follower = IDMVehicle(road, lane.position(s, 0), lane.heading_at(s), speed, target_speed=speed,
                          enable_lane_change=False)
    road.vehicles.append(follower)
    return ad, follower


def test_traffic_reacts_to_the_planned_ego():
    speeds = {}
    for mode in ("keep", "brake"):
        ad, follower = _with_follower(30.0)
        v0, t = ad.ego.speed, (np.arange(40) + 1) * 0.1
        x = v0 * t if mode == "keep" else np.where(t < v0 / 4, v0 * t - 2 * t ** 2, v0 ** 2 / 8)  # 4 m/s^2 stop
        result = ad.step_plan(np.stack([x, 0 * x], -1), plan_hz=10.0)
        assert not result.crashed.any() and not follower.crashed
        speeds[mode] = follower.speed
    assert speeds["brake"] < speeds["keep"] - 3.0


def test_collision_sets_highway_env_crashed():
    ad, follower = _with_follower(20.0, speed_delta=5.0)
    t = (np.arange(20) + 1) * 0.1
    result = ad.step_plan(np.stack([-8.0 * t, 0 * t], -1), plan_hz=10.0)  # reverse into it
    assert result.crashed.any() and follower.crashed and ad.crashed


@pytest.mark.parametrize("env_id", ENVS)
def test_record_scenes_gives_valid_91_step_scenes(env_id):
    scenes = list(record_scenes(env_id, 2, seed=7, config_overrides=SMALL))
    assert len(scenes) == 2 and len({s.scenario_id for s in scenes}) == 2
    for scene in scenes:
        scene.validate()
        assert scene.num_steps == 91 and scene.current_time_index == 10
        np.testing.assert_allclose(scene.timestamps_s, np.arange(91) * 0.1, atol=1e-12)
        assert scene.tracks.valid[scene.sdc_index].all() and scene.tracks.num_objects >= 2
        assert scene.route is not None and scene.route.valid.all()
        sd = signed_distance(scene.sdc_xy, scene.roadgraph.segments(FeatureKind.ROAD_EDGE))
        assert (sd < 0).all()  # highway-env said on-road at every step; so do the edges
        speed = np.linalg.norm(np.diff(scene.sdc_xy, axis=0), axis=1) / 0.1
        np.testing.assert_allclose(speed[1:], scene.tracks.speed[0, 1:-1], atol=1.5)  # states are consistent
        back = decode_scene(encode_scene(scene))
        np.testing.assert_array_equal(back.tracks.valid, scene.tracks.valid)
        np.testing.assert_allclose(back.tracks.x, scene.tracks.x)
    again = list(record_scenes(env_id, 2, seed=7, config_overrides=SMALL))
    assert [encode_scene(s) for s in again] == [encode_scene(s) for s in scenes]


@pytest.mark.parametrize("env_id", ["merge-v0", "intersection-v0"])
def test_live_episode_starts_where_its_recording_is_at_index_10(env_id):
    """closed-loop eval relies on this: same seed, same state at the log's current time."""
    env = make_env(env_id, SMALL)
    log = record_episode(env, env_id, 4)
    env.close()
    assert log is not None
    live = HighwayAdapter(env_id, 4, SMALL).scene()
    np.testing.assert_allclose(live.sdc_xy[:11], log.sdc_xy[:11], atol=1e-9)
    common, i, j = np.intersect1d(live.tracks.ids, log.tracks.ids, return_indices=True)
    assert len(common) >= 2
    np.testing.assert_allclose(live.tracks.xy[i, 10], log.tracks.xy[j, 10], atol=1e-9)


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError, match="unsupported highway-env id"):
        HighwayAdapter("parking-v0", seed=0)
    with pytest.raises(ValueError, match="simulation_frequency"):
        HighwayAdapter("highway-v0", seed=0, config_overrides={"simulation_frequency": 15})
    ad = HighwayAdapter("highway-v0", seed=0, config_overrides={"vehicles_count": 2}, warmup_steps=0)
    with pytest.raises(ValueError, match="finite"):
        ad.step_plan(np.array([[1.0, np.nan]]), plan_hz=10.0)
