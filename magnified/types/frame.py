"""Ego and world frames, angle wrapping, and the invariant check every scene type validates with."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from magnified.errors import MagnifiedError


class SceneError(MagnifiedError, ValueError):
    """A Scene (or one of its parts) breaks its documented shapes or invariants."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise SceneError(msg)


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class Frame:
    """A rigid 2-D frame: `origin_xy` (2,) [m] and `yaw` [rad] of the frame in world coordinates.

    `to_local` maps world points into this frame (+x along yaw, +y to its left);
    `to_world` is its inverse. The identity frame is the world frame.
    """

    origin_xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s], [s, c]])  # local -> world

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world [m] -> (..., 2) local [m]."""
        return (np.asarray(xy, dtype=np.float64) - np.asarray(self.origin_xy)) @ self.rotation

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) local [m] -> (..., 2) world [m]."""
        return np.asarray(xy, dtype=np.float64) @ self.rotation.T + np.asarray(self.origin_xy)

    def rotate_to_local(self, v: np.ndarray) -> np.ndarray:
        """Rotate (..., 2) vectors (velocities) into the frame."""
        return np.asarray(v, dtype=np.float64) @ self.rotation

    def heading_to_local(self, heading: np.ndarray) -> np.ndarray:
        """World heading [rad] -> local heading wrapped to (-pi, pi]."""
        return wrap_angle(np.asarray(heading) - self.yaw)

    def compose(self, inner: "Frame") -> "Frame":
        """The frame `inner`, given in this frame's coordinates, expressed in world coordinates."""
        origin = self.to_world(np.asarray(inner.origin_xy))
        return Frame((float(origin[0]), float(origin[1])), float(wrap_angle(self.yaw + inner.yaw)))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles [rad] to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)
