"""External disturbance torques τ_d(t) (N·m) applied to the simulated arm."""

from __future__ import annotations

import numpy as np


def paper(t: float) -> np.ndarray:
    """The six-joint disturbance of the paper's section 5 (N·m)."""
    decay = np.exp(-10.0 * t)
    return np.array([
        np.sin(t) + decay,
        0.4 * np.sin(np.pi * t),
        np.sin(t) + decay,
        0.2 * np.sin(2 * np.pi * t),
        np.sin(t) + decay,
        0.4 * np.sin(2 * np.pi * t),
    ])


class Disturbance:
    """`kind` 'paper' (needs six joints), 'constant' (`values`) or 'none', times `scale`."""

    KINDS = ("none", "paper", "constant")

    def __init__(self, kind: str, n: int, scale: float = 1.0, values: np.ndarray | None = None):
        if kind not in self.KINDS:
            raise ValueError(f"unknown disturbance kind {kind!r}")
        if kind == "paper" and n != 6:
            raise ValueError(f"the paper's disturbance is defined for 6 joints, the robot has {n}")
        self.kind = kind
        self.scale = float(scale)
        self._constant = np.zeros(n) if values is None else np.asarray(values, dtype=float)

    def __call__(self, t: float) -> np.ndarray:
        if self.kind == "paper":
            return self.scale * paper(t)
        if self.kind == "constant":
            return self.scale * self._constant
        return np.zeros_like(self._constant)
