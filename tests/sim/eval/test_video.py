"""Closed-loop MCAP for Foxglove: wall-clock log times 100 ms apart, and the layout's views have their topics."""
import json
import time

from mcap.reader import make_reader

from magnified.config import load_config
from sim.eval import video
from sim.eval.baselines import make_planner
from sim.eval.closed_loop import EvalSettings, evaluate_batch
from tests.fixtures import lead_braking_scene
from tests.magnified.io.test_foxglove import LAYOUT, check_paths, layout_paths, mcap_schemas


def _scene_mcap(tmp_path, **kw):
    (result,), _ = evaluate_batch([lead_braking_scene()], make_planner("constant_velocity", load_config()),
                                  EvalSettings(10, "log", "waypoint"), keep_traces=1)
    state, plans = result.final_state, result.plans
    images = [video.draw_frame(state, t, plans, px=64) for t in range(state.start, state.timestep + 1)]
    return video.write_mcap(tmp_path / "scene.mcap", state, plans, images, **kw), len(images)


def test_eval_mcap_log_times_are_wall_clock_one_step_apart(tmp_path):
    before = time.time_ns()
    path, steps = _scene_mcap(tmp_path)
    after = time.time_ns()
    with open(path, "rb") as f:
        reader = make_reader(f)
        (meta,) = [m for m in reader.iter_metadata() if m.name == "scene"]
        by_topic = {}
        for _, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append(message.log_time)
    start = int(meta.metadata["start_unix_ns"])
    assert before <= start <= after  # 2026, not 1970-01-01
    for topic, times in by_topic.items():
        assert times == [start + k * 100_000_000 for k in range(steps)], topic
    given, _ = _scene_mcap(tmp_path / "given", start_unix_ns=1_800_000_000 * 10**9)
    with open(given, "rb") as f:
        first = next(make_reader(f).iter_messages())[2]
    assert first.log_time == 1_800_000_000 * 10**9


def test_layout_image_and_scene_panels_name_the_eval_mcap_topics(tmp_path):
    path, _ = _scene_mcap(tmp_path)
    schemas = mcap_schemas(path)
    named = layout_paths(json.loads(LAYOUT.read_text()))
    for panel, paths in named.items():
        if panel.split("!")[0] in ("Image", "3D"):  # an evaluation has no /rollouts
            check_paths(paths, schemas, f"{path} ({panel})")
