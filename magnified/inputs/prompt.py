"""The model's text prompt for a scene: the paper's format (docs/design.md) and a compact CPU variant."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from magnified.config import PromptConfig
from magnified.types.route import sample_route, with_route
from magnified.types.scene import Scene
from magnified.types.frame import wrap_angle
from magnified.inputs.codec import COORD_SEPARATOR, WAYPOINT_SEPARATOR, format_number

# The fixed sentence pieces, in order. The built-in tokenizer has each one as a single token.
INTRO = "Answer in en: Assume I am at the coordinate 0,0.The high-level behavior attention is: "
ROUTE_LEAD = "go follow route:"
PAST_POSITION_LEAD = ". The past trajectory under vehicle coordinate is: "
PAST_VELOCITY_LEAD = ". The past ego velocity under vehicle coordinate is: "
PAST_ACCELERATION_LEAD = ". The past ego acceleration under vehicle coordinate is: "
AGENTS_LEAD = ". Other agent current locations under vehicle coordinate is: "
QUESTION = ". What is my future trajectory in next 8 seconds under vehicle coordinate?"
EMPTY_LIST = "none"  # written where a list has no valid entries
COMMANDS = ("go straight", "turn left", "turn right")
PHRASES = (INTRO, ROUTE_LEAD, PAST_POSITION_LEAD, PAST_VELOCITY_LEAD, PAST_ACCELERATION_LEAD, AGENTS_LEAD,
           QUESTION, EMPTY_LIST, *COMMANDS)

TURN_THRESHOLD_RAD = np.deg2rad(30.0)  # [rad] logged heading change beyond which the command is a turn


@dataclass(frozen=True)
class PromptStyle:
    """How thick a prompt's content is; the sentence structure and keywords are always the paper's.

    decimals          digits after the point of every number
    kinematic_points  how many of the newest past points state velocity and acceleration
                      (None: all of them, like the positions)
    """

    decimals: int
    kinematic_points: int | None = None


PROMPT_STYLES: dict[str, PromptStyle] = {}


def register_prompt_style(name: str, style: PromptStyle) -> None:
    """Add a style to PROMPT_STYLES; a name can be registered once."""
    if name in PROMPT_STYLES:
        raise ValueError(f"prompt style {name!r} is already registered")
    PROMPT_STYLES[name] = style


register_prompt_style("paper", PromptStyle(decimals=2))  # the paper: 2 decimals, full lists
# CPU default: 1 decimal, and velocity / acceleration only now (the past positions imply the rest).
register_prompt_style("compact", PromptStyle(decimals=1, kinematic_points=1))


def _points_text(xy: np.ndarray, valid: np.ndarray, decimals: int) -> str:
    """"x, y and x, y ..." for the valid rows of (K, 2) `xy`, or EMPTY_LIST when there are none."""
    rows = [f"{format_number(x, decimals)}{COORD_SEPARATOR}{format_number(y, decimals)}"
            for (x, y), ok in zip(np.asarray(xy, dtype=np.float64).tolist(), valid) if ok]
    return WAYPOINT_SEPARATOR.join(rows) if rows else EMPTY_LIST


@dataclass(frozen=True)
class PromptContent:
    """The numbers a prompt states, all in the SDC's frame at the current time (+x forward, +y left).

    route_xy (R, 2) [m], route_valid (R,)      sampled route points
    past_xy (P, 2) [m], past_valid (P,)        SDC positions, oldest first, the current one last
    past_velocity (P, 2) [m/s], past_acceleration (P, 2) [m/s^2], with their valid masks
    agents_xy (G, 2) [m]                       nearest valid agents' current centres, nearest first
    command                                    one of COMMANDS (from the logged future heading)
    """

    route_xy: np.ndarray
    route_valid: np.ndarray
    past_xy: np.ndarray
    past_valid: np.ndarray
    past_velocity: np.ndarray
    past_velocity_valid: np.ndarray
    past_acceleration: np.ndarray
    past_acceleration_valid: np.ndarray
    agents_xy: np.ndarray
    command: str


def high_level_command(scene: Scene) -> str:
    """"turn left" / "turn right" when the SDC's logged heading changes by more than 30 degrees
    between the current time and its last valid future step, else "go straight"."""
    sdc, t0 = scene.sdc_index, scene.current_time_index
    future_valid = np.flatnonzero(scene.tracks.valid[sdc, t0 + 1:])
    if future_valid.size == 0:
        return COMMANDS[0]
    last = t0 + 1 + int(future_valid[-1])
    change = float(wrap_angle(float(scene.tracks.heading[sdc, last]) - float(scene.tracks.heading[sdc, t0])))
    if change > TURN_THRESHOLD_RAD:
        return COMMANDS[1]
    if change < -TURN_THRESHOLD_RAD:
        return COMMANDS[2]
    return COMMANDS[0]


def prompt_content(scene: Scene, cfg: PromptConfig) -> PromptContent:
    """Gather what the prompt states, in the SDC's frame at scene.current_time_index."""
    frame = scene.ego_frame()
    tracks = scene.tracks.in_frame(frame)
    sdc, t0 = scene.sdc_index, scene.current_time_index
    route = with_route(scene).route.in_frame(frame)
    route_xy, route_valid = sample_route(route, cfg.num_route_points, cfg.route_interval)

    idx = t0 - cfg.past_stride * np.arange(cfg.num_past_points - 1, -1, -1)  # (P,) oldest first, t0 last
    in_range = idx >= 0
    idx_c = np.maximum(idx, 0)
    valid_row = tracks.valid[sdc]
    past_valid = in_range & valid_row[idx_c]
    past_xy = tracks.xy[sdc, idx_c]  # (P, 2)
    velocity = tracks.velocity[sdc].astype(np.float64)  # (T, 2)
    prev = np.maximum(idx_c - 1, 0)
    dt = scene.timestamps_s[idx_c] - scene.timestamps_s[prev]  # (P,) [s]
    accel_valid = past_valid & (idx >= 1) & valid_row[prev] & (dt > 0)
    accel = (velocity[idx_c] - velocity[prev]) / np.where(dt > 0, dt, 1.0)[:, None]  # (P, 2) backward difference

    others = np.flatnonzero(tracks.valid[:, t0] & (np.arange(tracks.num_objects) != sdc))
    agents_xy = tracks.xy[others, t0]  # (A', 2)
    order = np.argsort(np.hypot(agents_xy[:, 0], agents_xy[:, 1]), kind="stable")[: cfg.num_agents]
    return PromptContent(
        route_xy=route_xy, route_valid=route_valid,
        past_xy=past_xy, past_valid=past_valid,
        past_velocity=velocity[idx_c], past_velocity_valid=past_valid,
        past_acceleration=accel, past_acceleration_valid=accel_valid,
        agents_xy=agents_xy[order], command=high_level_command(scene))


def format_prompt(content: PromptContent, style: PromptStyle, use_route: bool) -> str:
    """The paper's prompt sentence filled with `content`."""
    d = style.decimals
    k = len(content.past_velocity) if style.kinematic_points is None else style.kinematic_points
    keep = np.arange(len(content.past_velocity)) >= len(content.past_velocity) - k  # (P,) the newest k
    behavior = ROUTE_LEAD + _points_text(content.route_xy, content.route_valid, d) if use_route else content.command
    return "".join((
        INTRO, behavior,
        PAST_POSITION_LEAD, _points_text(content.past_xy, content.past_valid, d),
        PAST_VELOCITY_LEAD, _points_text(content.past_velocity, content.past_velocity_valid & keep, d),
        PAST_ACCELERATION_LEAD, _points_text(content.past_acceleration, content.past_acceleration_valid & keep, d),
        AGENTS_LEAD, _points_text(content.agents_xy, np.ones(len(content.agents_xy), bool), d),
        QUESTION,
    ))


def build_prompt(scene: Scene, cfg: PromptConfig) -> str:
    """The prompt for `scene` at its current time index, in cfg.style (a PROMPT_STYLES key)."""
    if cfg.style not in PROMPT_STYLES:
        raise ValueError(f"unknown prompt style {cfg.style!r} (known: {', '.join(sorted(PROMPT_STYLES))})")
    return format_prompt(prompt_content(scene, cfg), PROMPT_STYLES[cfg.style], cfg.use_route)
