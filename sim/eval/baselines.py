"""Evaluation policies: the log (expert replay), constant velocity, and checkpoints via magnified.policy.planner."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from magnified.config import Config
from magnified.types.scene import Scene


@dataclass(frozen=True)
class PlanResult:
    """A baseline policy's plan for one scene (the fields the evaluator reads from any planner's result).

    xy        (N, 2) float64 [m] in the scene's ego frame at its current time, waypoint k at (k+1)/hz s
    parse_ok  always True: baselines write no text
    hz        [Hz] rate of xy (the evaluator reads it when present, else the planner's output_hz)
    """

    xy: np.ndarray
    parse_ok: bool
    hz: float


class LogPlanner:
    """Replays the expert: the SDC's logged future at the simulation rate, so it is followed exactly.

    It needs the log's future, which an observation of the simulated past does not hold, so it sets
    `uses_log`: the evaluator hands it the log scene at the current time instead of the observation.
    Invalid logged steps are filled by holding the last valid position (the origin if none).
    """

    uses_log = True

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.hz = cfg.trajectory.sim_hz
        self.num_points = int(round(cfg.trajectory.horizon_s * self.hz))

    def plan(self, scenes: list[Scene]) -> list[PlanResult]:
        out = []
        for scene in scenes:
            frame, t, sdc = scene.ego_frame(), scene.current_time_index, scene.sdc_index
            idx = t + 1 + np.arange(self.num_points)
            inside = idx < scene.num_steps
            ic = np.minimum(idx, scene.num_steps - 1)
            ok = inside & scene.tracks.valid[sdc, ic]
            xy = frame.to_local(scene.sdc_xy[ic])  # (N, 2)
            last = np.maximum.accumulate(np.where(ok, np.arange(len(ok)), -1))
            xy = np.where((last >= 0)[:, None], xy[np.maximum(last, 0)], 0.0)
            out.append(PlanResult(xy=xy, parse_ok=True, hz=self.hz))
        return out


class ConstantVelocityPlanner:
    """Keeps the SDC's current velocity (rotated into its frame) for the whole horizon."""

    uses_log = False

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.hz = cfg.trajectory.output_hz
        self.num_points = cfg.trajectory.num_waypoints

    def plan(self, scenes: list[Scene]) -> list[PlanResult]:
        out = []
        times = (np.arange(self.num_points) + 1) / self.hz  # (N,) [s]
        for scene in scenes:
            frame, t, sdc = scene.ego_frame(), scene.current_time_index, scene.sdc_index
            v = frame.rotate_to_local(scene.tracks.velocity[sdc, t])  # (2,) [m/s]
            out.append(PlanResult(xy=times[:, None] * v[None, :], parse_ok=True, hz=self.hz))
        return out


def _registry(**entries: type) -> dict[str, type]:
    return dict(entries)


POLICIES: dict[str, type] = _registry(log=LogPlanner, constant_velocity=ConstantVelocityPlanner)


def make_planner(spec: str, cfg: Config):
    """A planner for `spec`: a POLICIES name, or a checkpoint directory (loaded by magnified.policy.planner)."""
    if spec in POLICIES:
        return POLICIES[spec](cfg)
    path = Path(spec)
    if not path.exists():
        raise FileNotFoundError(
            f"policy {spec!r} is neither one of {', '.join(POLICIES)} nor an existing checkpoint directory")
    try:
        from magnified.policy.planner import load_planner
    except ImportError as e:  # the model stack is optional for the baselines
        raise NotImplementedError(f"checkpoint policies need magnified.policy.planner.load_planner, which failed to import: {e}") from e
    return load_planner(str(path), cfg)


def policy_name(spec: str) -> str:
    """A short name for output folders: the POLICIES key, or run/step for a checkpoint directory."""
    if spec in POLICIES:
        return spec
    p = Path(spec).resolve()
    if p.parent.name == "checkpoints":
        return f"{p.parent.parent.name}_{p.name}"
    return p.name


def plan_rate(planner, result) -> float:
    """[Hz] of a plan result: its own `hz` when it has one, else its planner's trajectory.output_hz."""
    hz = getattr(result, "hz", None)
    if hz:
        return float(hz)
    return float(planner.cfg.trajectory.output_hz)
