"""Reference trajectories: q_d(t), q̇_d(t), q̈_d(t) sampled at any time, analytically."""

from __future__ import annotations

import numpy as np

from hilctl.jit import kernel


class Sine:
    """q_d = offset + amplitude·sin(ω t + phase) per joint; the paper's reference is amplitude 1, ω 1 rad/s."""

    def __init__(self, amplitude: np.ndarray, omega: np.ndarray, phase: np.ndarray, offset: np.ndarray):
        self.amplitude = np.asarray(amplitude, dtype=float)
        self.omega = np.asarray(omega, dtype=float)
        self.phase = np.asarray(phase, dtype=float)
        self.offset = np.asarray(offset, dtype=float)

    def start_from(self, q0: np.ndarray) -> None:
        """A fixed reference: where the arm starts changes nothing (BlendFromPose blends into one)."""

    def sample(self, t: float) -> np.ndarray:
        """Rows q_d, q̇_d, q̈_d."""
        out = np.empty((3, self.amplitude.size))
        sample_sine(t, self.amplitude, self.omega, self.phase, self.offset, out)
        return out


@kernel
def sample_sine(t, amplitude, omega, phase, offset, out):
    for j in range(out.shape[1]):
        arg = omega[j] * t + phase[j]
        sin, cos = np.sin(arg), np.cos(arg)
        out[0, j] = offset[j] + amplitude[j] * sin
        out[1, j] = amplitude[j] * omega[j] * cos
        out[2, j] = -amplitude[j] * omega[j] ** 2 * sin


class BlendFromPose:
    """Starts at the measured pose and blends into `inner` over `blend_s` with a quintic
    s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ (zero velocity and acceleration at both ends of the blend):
    q_d = q0 + s·(q_inner − q0). The loop calls start_from(q0) once it has measured the pose."""

    def __init__(self, inner, blend_s: float, relative: bool = False):
        self.inner, self.blend_s, self.relative = inner, blend_s, relative
        self.q0: np.ndarray | None = None

    def start_from(self, q0: np.ndarray) -> None:
        """relative: the reference's offset is taken from the measured pose, so the arm moves around
        where it stands instead of travelling to an absolute pose."""
        self.q0 = np.array(q0, dtype=float)
        if self.relative:
            self.inner.offset = self.inner.offset + self.q0

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q, qd, qdd = self.inner.sample(t)
        if self.q0 is None or t >= self.blend_s:
            return q, qd, qdd
        T = self.blend_s
        x = max(t, 0.0) / T
        s = x**3 * (10 - 15 * x + 6 * x * x)
        ds = 30 * x * x * (1 - x) ** 2 / T
        dds = 60 * x * (1 - x) * (1 - 2 * x) / T**2
        gap = q - self.q0
        return self.q0 + s * gap, ds * gap + s * qd, dds * gap + 2 * ds * qd + s * qdd
