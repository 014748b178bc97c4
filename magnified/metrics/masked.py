"""A value with its validity mask: what every metric returns (STYLE: never a sentinel)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Masked:
    """A metric value (...) and its validity mask (...) bool; the value is meaningless where invalid."""

    value: np.ndarray
    valid: np.ndarray

    def __iter__(self):
        return iter((self.value, self.valid))
