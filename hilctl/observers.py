"""State and disturbance observers: from measured positions y_k and the torque τ_{k-1} held over the
last period, estimate q̂, q̂̇ and the lumped disturbance â (acceleration units, rad/s²).

Every observer predicts with τ_{k-1} and then corrects with y_k, so the estimate returned at step k
is the estimate *of* step k (a plain forward-Euler ESO would return step k+1 and bias q̂ by ≈ q̇·dt).
The nominal dynamics q̈ = M0⁻¹(τ − n0) + a come from a `Dynamics` object, so the filters can be
checked against textbook ones on linear systems.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import pinocchio as pin


class Dynamics(Protocol):
    n: int

    def accel(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """M0⁻¹(τ − n0(q, v))."""

    def accel_derivatives(self, q, v, tau) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q̈, ∂q̈/∂q, ∂q̈/∂v) of the nominal forward dynamics."""


class NominalDynamics:
    """The nominal arm's forward dynamics through Pinocchio (own Data)."""

    def __init__(self, model: pin.Model):
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self._zero = np.zeros(model.nv)

    def accel(self, q, v, tau):
        return pin.aba(self.model, self.data, q, v, tau)

    def accel_derivatives(self, q, v, tau):
        pin.computeABADerivatives(self.model, self.data, q, v, tau)
        return self.data.ddq, self.data.ddq_dq, self.data.ddq_dv

    def inertia_times(self, q, x):
        """M0(q)·x as RNEA(q, 0, x) − g(q): two recursive passes, no mass matrix formed."""
        return pin.rnea(self.model, self.data, q, self._zero, x) - pin.computeGeneralizedGravity(
            self.model, self.data, q)


def fal(x: np.ndarray, alpha: float, delta: float) -> np.ndarray:
    """Han's fal: linear x/δ^(1−α) inside |x| ≤ δ, |x|^α·sign(x) outside; continuous at |x| = δ."""
    ax = np.abs(x)
    return np.where(ax <= delta, x / delta ** (1.0 - alpha), np.sign(x) * ax**alpha)


def jerk_noise_q(q_a: float, dt: float) -> np.ndarray:
    """Discrete process noise (3×3) of a triple integrator driven by white jerk noise of density q_a."""
    return q_a * np.array([
        [dt**5 / 20, dt**4 / 8, dt**3 / 6],
        [dt**4 / 8, dt**3 / 3, dt**2 / 2],
        [dt**3 / 6, dt**2 / 2, dt],
    ])


def jerk_density(omega0: float, measurement_std: float, dt: float) -> float:
    """Jerk density that gives a Kalman filter of bandwidth ≈ ω0 (Butterworth poles of radius
    (q_a / r)^(1/6) for a triple integrator, with r = σ²·dt the measurement noise density)."""
    return omega0**6 * measurement_std**2 * dt


class Observer:
    name = "observer"

    def __init__(self, n: int):
        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self.a = np.zeros(n)

    def reset(self, y0: np.ndarray) -> None:
        """Start from the measured pose at rest, so nothing jumps on (re)activation."""
        self.q[:] = y0
        self.qd[:] = 0.0
        self.a[:] = 0.0

    def update(self, y: np.ndarray, tau_prev: np.ndarray) -> None:
        raise NotImplementedError


class FiniteDifference(Observer):
    """No observer: q̂ = y, q̂̇ by backward difference, â = 0 (the NFTSMC baseline)."""

    name = "none"

    def __init__(self, n: int, dt: float):
        super().__init__(n)
        self.dt = dt

    def update(self, y, tau_prev):
        self.qd[:] = (y - self.q) / self.dt
        self.q[:] = y


class HanESO(Observer):
    """Han's nonlinear ESO per joint, z = (q̂, q̂̇, â), with the nominal model as known part f0."""

    name = "eso"

    def __init__(self, dynamics: Dynamics, dt: float, omega0: float, alpha1: float, alpha2: float,
                 delta: float):
        super().__init__(dynamics.n)
        self.dyn, self.dt = dynamics, dt
        self.beta = (3.0 * omega0, 3.0 * omega0**2, omega0**3)
        self.alpha1, self.alpha2, self.delta = alpha1, alpha2, delta

    def update(self, y, tau_prev):
        dt = self.dt
        b1, b2, b3 = self.beta
        qdd = self.dyn.accel(self.q, self.qd, tau_prev) + self.a
        self.q += dt * self.qd + 0.5 * dt * dt * qdd
        self.qd += dt * qdd
        err = self.q - y
        self.q -= dt * b1 * err
        self.qd -= dt * b2 * fal(err, self.alpha1, self.delta)
        self.a -= dt * b3 * fal(err, self.alpha2, self.delta)


class EkfEso(Observer):
    """Extended Kalman filter over x = [q, q̇, a] (3n states, coupled through the nominal dynamics'
    Jacobian), a modelled as a random walk driven by white jerk noise; Joseph-form covariance update."""

    name = "ekf-eso"

    def __init__(self, dynamics: Dynamics, dt: float, omega0: float, measurement_std: float,
                 initial_std: tuple[float, float, float] = (1e-3, 1e-2, 1.0)):
        n = dynamics.n
        super().__init__(n)
        self.dyn, self.dt, self.n = dynamics, dt, n
        q3 = jerk_noise_q(jerk_density(omega0, measurement_std, dt), dt)
        self.Q = np.kron(q3, np.eye(n))
        self.R = measurement_std**2 * np.eye(n)
        self.P0 = np.diag(np.repeat(np.square(initial_std), n))
        self.P = self.P0.copy()
        self._I, self._I3 = np.eye(n), np.eye(3 * n)
        # F's blocks that do not depend on the state are set once; update() fills the four that do.
        self.F = np.eye(3 * n)
        self.F[:n, 2 * n:] = 0.5 * dt * dt * self._I
        self.F[n:2 * n, 2 * n:] = dt * self._I

    def reset(self, y0):
        super().reset(y0)
        self.P[:] = self.P0

    def update(self, y, tau_prev):
        n, dt, F = self.n, self.dt, self.F
        q, v, a = self.q, self.qd, self.a
        acc, j_q, j_v = self.dyn.accel_derivatives(q, v, tau_prev)
        qdd = acc + a
        # x⁻ = f(x): constant-acceleration step over dt; F is its exact Jacobian.
        q += dt * v + 0.5 * dt * dt * qdd
        v += dt * qdd
        half, eye = 0.5 * dt * dt, self._I
        F[:n, :n] = eye + half * j_q
        F[:n, n:2 * n] = dt * eye + half * j_v
        F[n:2 * n, :n] = dt * j_q
        F[n:2 * n, n:2 * n] = eye + dt * j_v
        P = F @ self.P @ F.T + self.Q
        # H = [I 0 0]: P Hᵀ is P's first n columns, H P Hᵀ its top-left block.
        PHt = P[:, :n]
        K = np.linalg.solve(PHt[:n] + self.R, PHt.T).T
        innovation = y - q
        correction = K @ innovation
        q += correction[:n]
        v += correction[n:2 * n]
        a += correction[2 * n:]
        IKH = self._I3.copy()
        IKH[:, :n] -= K
        self.P = IKH @ P @ IKH.T + K @ self.R @ K.T


def steady_state_gain(dt: float, q3: np.ndarray, r: float, max_doublings: int = 64) -> np.ndarray:
    """Steady-state Kalman gain (3,) of the triple integrator [q, q̇, a] measured in q.

    The prior covariance solves the filter's discrete algebraic Riccati equation; the structured
    doubling algorithm gets it to machine precision in a few dozen steps, where plain Riccati
    iteration needs thousands and stops short for slow filters.
    """
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    eye = np.eye(3)
    A, G, P = F.T.copy(), np.zeros((3, 3)), q3.copy()
    G[0, 0] = 1.0 / r  # Hᵀ R⁻¹ H with H = [1 0 0]
    for _ in range(max_doublings):
        W = np.linalg.inv(eye + G @ P)
        A, G, P_next = A @ W @ A, G + A @ W @ G @ A.T, P + A.T @ P @ W @ A
        converged = np.allclose(P_next, P, rtol=1e-15, atol=0.0)
        P = P_next
        if converged:
            break
    return P[:, 0] / (P[0, 0] + r)


class KfEso(Observer):
    """The cheap variant: decoupled per-joint Kalman ESO with a constant steady-state gain; the nominal
    dynamics enter only as a known input (no Jacobian, no covariance propagation)."""

    name = "kf-eso"

    def __init__(self, dynamics: Dynamics, dt: float, omega0: float, measurement_std: float):
        super().__init__(dynamics.n)
        self.dyn, self.dt = dynamics, dt
        q3 = jerk_noise_q(jerk_density(omega0, measurement_std, dt), dt)
        self.gain = steady_state_gain(dt, q3, measurement_std**2)

    def update(self, y, tau_prev):
        dt = self.dt
        qdd = self.dyn.accel(self.q, self.qd, tau_prev) + self.a
        self.q += dt * self.qd + 0.5 * dt * dt * qdd
        self.qd += dt * qdd
        innovation = y - self.q
        g1, g2, g3 = self.gain
        self.q += g1 * innovation
        self.qd += g2 * innovation
        self.a += g3 * innovation
