"""Reference trajectories: q_d(t), q̇_d(t), q̈_d(t) sampled at any time, analytically."""

from __future__ import annotations

import numpy as np


class Sine:
    """q_d = offset + amplitude·sin(ω t + phase) per joint; the paper's reference is amplitude 1, ω 1 rad/s."""

    def __init__(self, amplitude: np.ndarray, omega: np.ndarray, phase: np.ndarray, offset: np.ndarray):
        self.amplitude = np.asarray(amplitude, dtype=float)
        self.omega = np.asarray(omega, dtype=float)
        self.phase = np.asarray(phase, dtype=float)
        self.offset = np.asarray(offset, dtype=float)

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        arg = self.omega * t + self.phase
        sin, cos = np.sin(arg), np.cos(arg)
        q = self.offset + self.amplitude * sin
        qd = self.amplitude * self.omega * cos
        qdd = -self.amplitude * self.omega**2 * sin
        return q, qd, qdd
