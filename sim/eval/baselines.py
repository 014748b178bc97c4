"""Evaluation policies: the log (expert replay), constant velocity, and checkpoints via magnified.policy.planner."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from magnified.config import Config
from magnified.types.scene import Scene
from magnified.policy.base import PlanResult
from magnified.policy.planner import load_planner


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

    def plan(self, scenes: list[Scene], generator: torch.Generator | None = None) -> list[PlanResult]:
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
            out.append(PlanResult(xy=xy, hz=self.hz, num_parsed=len(xy), parse_ok=True))
        return out


class ConstantVelocityPlanner:
    """Keeps the SDC's current velocity (rotated into its frame) for the whole horizon."""

    uses_log = False

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.hz = cfg.trajectory.output_hz
        self.num_points = cfg.trajectory.num_waypoints

    def plan(self, scenes: list[Scene], generator: torch.Generator | None = None) -> list[PlanResult]:
        out = []
        times = (np.arange(self.num_points) + 1) / self.hz  # (N,) [s]
        for scene in scenes:
            frame, t, sdc = scene.ego_frame(), scene.current_time_index, scene.sdc_index
            v = frame.rotate_to_local(scene.tracks.velocity[sdc, t])  # (2,) [m/s]
            out.append(PlanResult(xy=times[:, None] * v[None, :], hz=self.hz, num_parsed=self.num_points, parse_ok=True))
        return out


def along_path(xy: np.ndarray, share: float) -> np.ndarray:
    """(N, 2) waypoints of a path from the origin, each moved to `share` of its arc length along the same path."""
    pts = np.vstack([np.zeros((1, 2)), np.asarray(xy, np.float64)])  # (N + 1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])  # (N + 1,) non-decreasing
    target = share * s[1:]
    return np.stack([np.interp(target, s, pts[:, 0]), np.interp(target, s, pts[:, 1])], axis=1)


class ProgressScaled:
    """A control (eval.progress_scale): another planner's plans, each waypoint moved back along the plan's own path
    to a share of its arc length. It tells what driving less far alone does to the rates: a policy that lowers
    them no more than this at the same route progress has learned to slow down, not to avoid."""

    def __init__(self, planner, share: float):
        if not 0.0 < share <= 1.0:
            raise ValueError(f"eval.progress_scale must be in (0, 1], not {share}")
        self.planner, self.share = planner, share
        self.uses_log = planner.uses_log

    def plan(self, scenes: list[Scene], **kw) -> list[PlanResult]:
        return [dataclasses.replace(p, xy=along_path(p.xy, self.share)) for p in self.planner.plan(scenes, **kw)]


def matching_share(base_eval: str | Path, other_eval: str | Path) -> float:
    """The eval.progress_scale that drives BASE's plans about as far as OTHER's: the ratio of their open-loop route
    progress (each eval directory's metrics.json), at most 1."""
    progress = []
    for d in (base_eval, other_eval):
        path = Path(d) / "metrics.json"
        try:
            progress.append(float(json.loads(path.read_text())["open_loop"]["route_progress"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"no open-loop route progress in {path} ({e})") from None
    if not progress[0] > 0:
        raise ValueError(f"{base_eval}: route progress {progress[0]} leaves nothing to scale")
    return min(1.0, round(progress[1] / progress[0], 4))


def _registry(**entries: type) -> dict[str, type]:
    return dict(entries)


POLICIES: dict[str, type] = _registry(log=LogPlanner, constant_velocity=ConstantVelocityPlanner)


def make_planner(spec: str, cfg: Config):
    """A planner for `spec`: a POLICIES name, or a checkpoint directory (loaded by magnified.policy.planner);
    wrapped in ProgressScaled when eval.progress_scale < 1."""
    if spec in POLICIES:
        planner = POLICIES[spec](cfg)
    else:
        path = Path(spec)
        if not path.exists():
            raise FileNotFoundError(
                f"policy {spec!r} is neither one of {', '.join(POLICIES)} nor an existing checkpoint directory")
        planner = load_planner(str(path), cfg)
    return planner if cfg.eval.progress_scale == 1.0 else ProgressScaled(planner, cfg.eval.progress_scale)


def policy_name(spec: str) -> str:
    """A short name for output folders: the POLICIES key, or run/step for a checkpoint directory."""
    if spec in POLICIES:
        return spec
    p = Path(spec).resolve()
    if p.parent.name == "checkpoints":
        return f"{p.parent.parent.name}_{p.name}"
    return p.name
