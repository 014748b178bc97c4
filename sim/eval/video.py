"""Closed-loop videos: BEV frames (map, agents, plan, executed path, log) written as MP4, and as MCAP for Foxglove."""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from magnified.metrics.geometry import box_corners, boxes_overlap
from magnified.types.roadgraph import FeatureKind
from magnified.types.frame import Frame
from sim.simulator import SimState

from magnified.io.archive import BEV_TOPIC, PLAN_TOPIC
from magnified.io.foxglove import descriptor_set, foxglove_messages

FRAME_PX = 512  # [px] video side (a multiple of 16, as H.264 wants)
VIEW_M = 80.0  # [m] side of the square the video shows, centred on the ego
FPS = 10  # the simulation rate: one frame per step
# BGR colours
COLOURS = {"lane": (70, 70, 70), "line": (120, 120, 120), "edge": (230, 230, 230), "log": (0, 200, 255),
           "executed": (60, 220, 60), "plan": (255, 60, 200), "agent": (200, 120, 40), "hit": (0, 0, 255),
           "ego": (60, 220, 60), "text": (255, 255, 255)}
_SHIFT = 4


class _View:
    """World [m] -> pixels: centred on `centre`, rotated so `yaw` points up."""

    def __init__(self, centre: np.ndarray, yaw: float, px: int = FRAME_PX, view_m: float = VIEW_M):
        self.frame, self.scale, self.half = Frame((float(centre[0]), float(centre[1])), float(yaw)), px / view_m, px / 2

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        local = self.frame.to_local(xy)
        px = np.stack([self.half - local[..., 1] * self.scale, self.half - local[..., 0] * self.scale], -1)
        return np.round(np.clip(px, -1e5, 1e5) * (1 << _SHIFT)).astype(np.int32)


def _polyline(img, view, xy, colour, width=1) -> None:
    if len(xy) >= 2:
        cv2.polylines(img, [view(xy)], False, colour, width, cv2.LINE_AA, _SHIFT)


def draw_frame(state: SimState, step: int, plans: tuple, px: int = FRAME_PX) -> np.ndarray:
    """(px, px, 3) uint8 RGB BEV of the finished simulation `state` at time index `step`.

    Road edges white, lanes/lines grey; the log's ego path (orange), the executed ego path so far
    (green), the plan being executed (magenta), other agents (blue, red when overlapping the ego).
    """
    log, sdc, start = state.log, state.sdc, state.start
    img = np.zeros((px, px, 3), np.uint8)
    view = _View(np.array([state.x[sdc, step], state.y[sdc, step]]), float(state.heading[sdc, start]), px)
    for kind, colour in ((FeatureKind.LANE, "lane"), (FeatureKind.ROAD_LINE, "line"), (FeatureKind.ROAD_EDGE, "edge")):
        for f in log.roadgraph.of_kind(kind):
            _polyline(img, view, f.points[:, :2], COLOURS[colour], 2 if kind == FeatureKind.ROAD_EDGE else 1)
    tr = log.tracks
    log_ok = tr.valid[sdc, start:]
    _polyline(img, view, tr.xy[sdc, start:][log_ok], COLOURS["log"], 1)
    if log_ok.size and step < tr.num_steps and tr.valid[sdc, step]:
        c = box_corners(tr.x[sdc, step], tr.y[sdc, step], tr.heading[sdc, step], tr.length[sdc, step], tr.width[sdc, step])
        cv2.polylines(img, [view(c)], True, COLOURS["log"], 1, cv2.LINE_AA, _SHIFT)
    ex = np.stack([state.x[sdc, start:step + 1], state.y[sdc, start:step + 1]], -1)
    _polyline(img, view, ex, COLOURS["executed"], 3)
    current = [p for s, p in plans if start + s <= step]
    if current:
        _polyline(img, view, np.concatenate([ex[-1:], current[-1]]), COLOURS["plan"], 2)
    ego = box_corners(state.x[sdc, step], state.y[sdc, step], state.heading[sdc, step],
                      state.length[sdc, step], state.width[sdc, step])  # (4, 2)
    others = np.flatnonzero(state.valid[:, step] & (np.arange(state.x.shape[0]) != sdc))
    boxes = box_corners(state.x[others, step], state.y[others, step], state.heading[others, step],
                        state.length[others, step], state.width[others, step])  # (A', 4, 2)
    hit = boxes_overlap(ego[None], boxes) if len(others) else np.zeros(0, bool)
    for b, h in zip(boxes, hit):
        cv2.fillPoly(img, [view(b)], COLOURS["hit" if h else "agent"], cv2.LINE_AA, _SHIFT)
    cv2.fillPoly(img, [view(ego)], COLOURS["ego"], cv2.LINE_AA, _SHIFT)
    label = f"{log.scenario_id}  t={(step - start) / 10:.1f}s" + ("  OVERLAP" if hit.any() else "")
    cv2.putText(img, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, COLOURS["text"], 1, cv2.LINE_AA)
    x = 8
    for name, text in (("executed", "executed"), ("plan", "plan"), ("log", "log"), ("agent", "agents")):
        cv2.putText(img, text, (x, px - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, COLOURS[name], 1, cv2.LINE_AA)
        x += 12 * len(text) + 16
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def frames(state: SimState, plans: tuple, px: int = FRAME_PX) -> list[np.ndarray]:
    """One frame per simulated step, the start included."""
    return [draw_frame(state, t, plans, px) for t in range(state.start, state.timestep + 1)]


def write_mp4(path: str | Path, images: list[np.ndarray], fps: int = FPS) -> Path:
    """H.264 MP4 through imageio-ffmpeg (yuv420p, playable everywhere)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(path, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=16,
                            ffmpeg_log_level="error") as w:
        for im in images:
            w.append_data(im)
    return path


# ----------------------------------------------------------------------------- MCAP (Foxglove)


def _cube(cube, x, y, heading, length, width, rgba) -> None:
    cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = float(x), float(y), 0.75
    cube.pose.orientation.z, cube.pose.orientation.w = float(np.sin(heading / 2)), float(np.cos(heading / 2))
    cube.size.x, cube.size.y, cube.size.z = float(length), float(width), 1.5
    cube.color.r, cube.color.g, cube.color.b, cube.color.a = rgba


def _line(entity, xy: np.ndarray, rgba, thickness: float = 0.3) -> None:
    line = entity.lines.add(type=0, thickness=thickness, scale_invariant=False)
    line.pose.orientation.w = 1.0
    line.color.r, line.color.g, line.color.b, line.color.a = rgba
    for x, y in np.asarray(xy, np.float64).reshape(-1, 2):
        line.points.add(x=float(x), y=float(y), z=0.1)


def scene_update(state: SimState, step: int, plans: tuple, stamp_ns: int) -> bytes:
    """/plan at one step: a foxglove.SceneUpdate in the world frame with the ego box, the plan being
    executed, the executed path, the log's ego path and the other agents."""

    fox = foxglove_messages()
    update = fox["foxglove.SceneUpdate"]()
    sdc, start, tr = state.sdc, state.start, state.log.tracks
    ents = {name: update.entities.add(frame_id="world", id=name) for name in ("ego", "plan", "executed", "log", "agents")}
    for e in ents.values():
        e.timestamp.seconds, e.timestamp.nanos = divmod(int(stamp_ns), 1_000_000_000)
        e.metadata.add(key="scene", value=state.log.scenario_id)
    _cube(ents["ego"].cubes.add(), state.x[sdc, step], state.y[sdc, step], state.heading[sdc, step],
          state.length[sdc, step], state.width[sdc, step], (0.2, 0.9, 0.2, 0.9))
    current = [p for s, p in plans if start + s <= step]
    if current:
        _line(ents["plan"], current[-1], (1.0, 0.25, 0.8, 1.0))
    _line(ents["executed"], np.stack([state.x[sdc, start:step + 1], state.y[sdc, start:step + 1]], -1), (0.2, 0.9, 0.2, 1.0))
    _line(ents["log"], tr.xy[sdc, start:][tr.valid[sdc, start:]], (1.0, 0.8, 0.0, 1.0), 0.15)
    for i in np.flatnonzero(state.valid[:, step] & (np.arange(state.x.shape[0]) != sdc)):
        _cube(ents["agents"].cubes.add(), state.x[i, step], state.y[i, step], state.heading[i, step],
              state.length[i, step], state.width[i, step], (0.2, 0.45, 1.0, 0.8))
    return update.SerializeToString()


def write_mcap(path: str | Path, state: SimState, plans: tuple, images: list[np.ndarray], fps: int = FPS,
               start_unix_ns: int | None = None) -> Path:
    """The scene as MCAP: /bev (foxglove.CompressedImage, each video frame as PNG) and /plan
    (foxglove.SceneUpdate), one message each per step. Log times are wall-clock: the first step at
    `start_unix_ns` (default: when the file is written), then 1/fps apart, so a viewer shows the real date
    and the simulated seconds; the "scene" metadata records the start."""
    from mcap.writer import CompressionType, Writer

    start = time.time_ns() if start_unix_ns is None else int(start_unix_ns)
    fox = foxglove_messages()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".mcap.part")
    with open(tmp, "wb") as stream:
        w = Writer(stream, compression=CompressionType.ZSTD)
        w.start(profile="", library="magnified.sim.video")
        img_schema = w.register_schema("foxglove.CompressedImage", "protobuf", descriptor_set(fox["foxglove.CompressedImage"]))
        upd_schema = w.register_schema("foxglove.SceneUpdate", "protobuf", descriptor_set(fox["foxglove.SceneUpdate"]))
        bev = w.register_channel(BEV_TOPIC, "protobuf", img_schema)
        plan = w.register_channel(PLAN_TOPIC, "protobuf", upd_schema)
        w.add_metadata("scene", {"scenario_id": state.log.scenario_id, "start_index": str(state.start),
                                 "start_unix_ns": str(start)})
        for k, step in enumerate(range(state.start, state.timestep + 1)):
            stamp = start + k * 1_000_000_000 // fps
            ok, png = cv2.imencode(".png", cv2.cvtColor(images[k], cv2.COLOR_RGB2BGR))
            if not ok:
                raise RuntimeError(f"{path}: PNG encoding failed at step {step}")
            msg = fox["foxglove.CompressedImage"](frame_id="bev", data=png.tobytes(), format="png")
            msg.timestamp.seconds, msg.timestamp.nanos = divmod(stamp, 1_000_000_000)
            w.add_message(bev, log_time=stamp, publish_time=stamp, data=msg.SerializeToString(), sequence=k)
            w.add_message(plan, log_time=stamp, publish_time=stamp, data=scene_update(state, step, plans, stamp), sequence=k)
        w.finish()
    tmp.replace(path)
    return path
