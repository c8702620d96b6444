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
        blend_rows(np.zeros((3, 1)), np.zeros(1), 0.0, 0.0, 0.0)  # compiled (or loaded) now, not in cycle 1

    def start_from(self, q0: np.ndarray) -> None:
        """relative: the reference's offset is taken from the measured pose, so the arm moves around
        where it stands instead of travelling to an absolute pose."""
        self.q0 = np.array(q0, dtype=float)
        if self.relative:
            self.inner.offset = self.inner.offset + self.q0

    def sample(self, t: float) -> np.ndarray:
        """Rows q_d, q̇_d, q̈_d."""
        inner = self.inner.sample(t)
        if self.q0 is None or t >= self.blend_s:
            return inner
        T = self.blend_s
        x = max(t, 0.0) / T
        s = x**3 * (10 - 15 * x + 6 * x * x)
        ds = 30 * x * x * (1 - x) ** 2 / T
        dds = 60 * x * (1 - x) * (1 - 2 * x) / T**2
        out = np.array(inner, dtype=float)  # the inner reference's own arrays are left as they are
        blend_rows(out, self.q0, s, ds, dds)
        return out


@kernel
def blend_rows(out, q0, s, ds, dds):
    """out (rows q, q̇, q̈ of the inner reference) becomes the blend's: gap = q − q0, q0 + s·gap,
    ṡ·gap + s·q̇, s̈·gap + 2ṡ·q̇ + s·q̈ (a cycle's 6-vectors: one call instead of a dozen NumPy ones)."""
    for j in range(out.shape[1]):
        gap = out[0, j] - q0[j]
        qd, qdd = out[1, j], out[2, j]
        out[0, j] = q0[j] + s * gap
        out[1, j] = ds * gap + s * qd
        out[2, j] = dds * gap + 2 * ds * qd + s * qdd
