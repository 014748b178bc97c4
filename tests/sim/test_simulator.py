"""The stateless simulator: reset from the log, step, and observe the SIMULATED past as a Scene."""
import dataclasses

import numpy as np
import pytest

from magnified.config import load_config
from magnified.inputs.prompt import build_prompt
from magnified.inputs.raster import render
from sim import simulator
from sim.simulator import SimulationError
from tests.fixtures import AgentSpec, straight_road_scene


@pytest.fixture
def scene():
    return straight_road_scene(agents=(AgentSpec(x=20.0, y=3.7, speed=8.0), AgentSpec(x=-15.0, y=0.0, speed=10.0)),
                               yaw=0.7, origin=(100.0, -50.0))


def test_reset_copies_the_past_and_leaves_the_future_empty(scene):
    st = simulator.reset(scene)
    st.validate()
    t0 = scene.current_time_index
    assert st.timestep == st.start == t0 and st.end == t0 + 80
    np.testing.assert_array_equal(st.valid[:, : t0 + 1], scene.tracks.valid[:, : t0 + 1])
    assert not st.valid[:, t0 + 1:].any()
    np.testing.assert_allclose(st.x[:, : t0 + 1], scene.tracks.x[:, : t0 + 1])
    np.testing.assert_allclose(st.ego_pose()[:2], scene.sdc_xy[t0])


def test_step_moves_the_ego_to_the_action_and_replays_the_others(scene):
    st0 = simulator.reset(scene)
    before = {f.name: np.copy(getattr(st0, f.name)) for f in dataclasses.fields(st0) if isinstance(getattr(st0, f.name), np.ndarray)}
    action = np.array([101.0, -49.0, 0.5, 7.0])
    st1 = simulator.step(st0, action)
    for name, arr in before.items():  # stateless: the input state is untouched
        np.testing.assert_array_equal(getattr(st0, name), arr)
    t = st1.timestep
    assert t == st0.timestep + 1
    np.testing.assert_allclose([st1.x[0, t], st1.y[0, t], st1.heading[0, t]], action[:3])
    np.testing.assert_allclose(np.hypot(st1.vx[0, t], st1.vy[0, t]), 7.0)
    np.testing.assert_allclose(st1.x[1:, t], scene.tracks.x[1:, t])
    np.testing.assert_allclose(st1.y[1:, t], scene.tracks.y[1:, t])
    with pytest.raises(SimulationError, match="ego_action"):
        simulator.step(st1, np.array([np.nan, 0.0, 0.0, 0.0]))


def test_cannot_step_past_the_horizon(scene):
    st = simulator.reset(scene, horizon_steps=3)
    for _ in range(3):
        st = simulator.step(st, st.ego_pose())
    assert st.done
    with pytest.raises(SimulationError, match="horizon"):
        simulator.step(st, st.ego_pose())
    with pytest.raises(SimulationError, match="unknown agent model"):
        simulator.reset(scene, agents="teleport")


def test_observe_shows_the_simulated_history_not_the_log(scene):
    cfg = load_config()
    st = simulator.reset(scene)
    pose = st.ego_pose()
    for _ in range(5):  # the ego stands still while its log drives on
        st = simulator.step(st, np.array([pose[0], pose[1], pose[2], 0.0]))
    obs = simulator.observe(st)
    obs.validate()
    t = obs.current_time_index
    assert t == scene.current_time_index + 5
    np.testing.assert_allclose(obs.sdc_xy[t], pose[:2])
    assert np.linalg.norm(scene.sdc_xy[t] - pose[:2]) > 4.0  # the log is elsewhere
    assert not obs.tracks.valid[:, t + 1:].any()  # no future leaks
    np.testing.assert_allclose(obs.tracks.xy[1:, t], scene.tracks.xy[1:, t])
    # The route comes from the log and stays time-indexed: the 5 simulated steps are dropped.
    ahead = obs.in_ego_frame().route
    assert ahead.valid.any() and np.all(ahead.xy[ahead.valid][:, 0] > 0)
    log_route = simulator.reset(scene).log.route
    np.testing.assert_array_equal(obs.route.xy, log_route.xy[5:])
    # The shared model inputs work unchanged on it.
    raster = render(obs, cfg.raster)
    assert raster.shape == (cfg.raster.raster_px, cfg.raster.raster_px, 3) and raster[..., 1].any()
    assert "0,0" in build_prompt(obs, cfg.prompt)


def test_observe_extends_a_short_log(scene):
    tr, t0 = scene.tracks, scene.current_time_index
    per_step = ("x", "y", "z", "heading", "vx", "vy", "length", "width", "height", "valid")
    cut = dataclasses.replace(scene, timestamps_s=scene.timestamps_s[:40], traffic_lights=None,
                              tracks=dataclasses.replace(tr, **{n: getattr(tr, n)[:, :40] for n in per_step}))
    st = simulator.reset(cut)
    assert st.x.shape[1] == t0 + 81
    for _ in range(80):
        st = simulator.step(st, st.ego_pose())
    obs = simulator.observe(st)
    obs.validate()
    assert obs.num_steps == t0 + 81 and len(obs.timestamps_s) == t0 + 81
    assert not st.valid[1:, 40:].any()  # log-replayed agents vanish where the log ends
