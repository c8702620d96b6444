"""State and disturbance observers: from measured positions y_k and the torque τ_{k-1} held over the
last period, estimate q̂, q̂̇ and the lumped disturbance â (acceleration units, rad/s²).

Every observer predicts with τ_{k-1} and then corrects with y_k, so the estimate returned at step k
is the estimate *of* step k (a plain forward-Euler ESO would return step k+1 and bias q̂ by ≈ q̇·dt).
A measurement that comes `periods` periods after the last one (a real-time loop that skipped periods,
the motors holding τ_{k-1} meanwhile) is predicted over all of them, as a Kalman filter treats missing
measurements: taken as one period's, the estimate would lag and the disturbance estimate absorb the
difference, which on the arm drives the loop unstable after a few skips.
The nominal dynamics q̈ = M0⁻¹(τ − n0) + a come from a `Dynamics` object, so the filters can be
checked against textbook ones on linear systems.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import pinocchio as pin

from hilctl import rigidbody
from hilctl import rigidbody_derivatives as derivatives
from hilctl.jit import kernel


class Dynamics(Protocol):
    n: int

    def accel(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """M0⁻¹(τ − n0(q, v))."""

    def accel_derivatives(self, q, v, tau) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q̈, ∂q̈/∂q, ∂q̈/∂v) of the nominal forward dynamics."""


def serial_chain(model: pin.Model) -> rigidbody.SerialChain | None:
    """The model's compiled form (hilctl.rigidbody), or None where it is not a serial revolute chain:
    then Pinocchio's algorithms serve it, called from Python."""
    try:
        return rigidbody.SerialChain.of(model)
    except rigidbody.UnsupportedModel:
        return None


class NominalDynamics:
    """The nominal arm's forward dynamics (own Data); with `friction` (a hilctl.model.JointFriction),
    q̈ = M0⁻¹(τ − n0 − τ_f(q̇)). `chain`: the compiled form of a serial revolute chain
    (hilctl.rigidbody, held to Pinocchio by tests/test_rigidbody.py), None for any other model, which
    Pinocchio's algorithms serve."""

    def __init__(self, model: pin.Model, friction=None):
        self.model = model
        self.friction = friction
        self.data = model.createData()
        self.n = model.nv
        self._zero = np.zeros(model.nv)
        # Without gravity, RNEA(q, 0, x) is M0(q)·x: one recursive pass, no mass matrix formed.
        self._weightless = pin.Model(model)
        self._weightless.gravity = pin.Motion.Zero()
        self._weightless_data = self._weightless.createData()
        self._no_gravity = np.zeros(6)
        self.chain = serial_chain(model)
        if self.chain is not None:
            n = self.n
            self._derivatives = (np.zeros(n), np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n)))

    def accel(self, q, v, tau):
        if self.friction is not None:
            tau = tau - self.friction.torque(v)
        if self.chain is not None:
            qdd = np.empty(self.n)
            rigidbody.aba(self.chain.links, self.chain.base_acc, q, v, tau, qdd)
            return qdd
        return pin.aba(self.model, self.data, q, v, tau)

    def accel_derivatives(self, q, v, tau):
        if self.friction is not None:
            tau = tau - self.friction.torque(v)
        if self.chain is not None:
            ddq, ddq_dq, ddq_dv, minv = self._derivatives
            derivatives.aba_derivatives(self.chain.links, self.chain.base_acc, q, v, tau, ddq, ddq_dq, ddq_dv, minv)
        else:
            pin.computeABADerivatives(self.model, self.data, q, v, tau)
            ddq, ddq_dq, ddq_dv = self.data.ddq, self.data.ddq_dq, self.data.ddq_dv
        if self.friction is None:
            return ddq, ddq_dq, ddq_dv
        # ∂q̈/∂q̇ gains −M0⁻¹·diag(∂τ_f/∂q̇); Minv here is the whole matrix (∂q̈/∂τ).
        minv = self._derivatives[3] if self.chain is not None else self.data.Minv
        return ddq, ddq_dq, ddq_dv - minv * self.friction.slope(v)

    def inertia_times(self, q, x):
        """M0(q)·x: the RNEA without gravity at q̇ = 0 (compiled for a serial chain: the one a simulation's
        compiled cycles compute, hilctl.sim_cycles)."""
        if self.chain is not None:
            out = np.empty(self.n)
            rigidbody.rnea(self.chain.links, self._no_gravity, q, self._zero, x, out)
            return out
        return pin.rnea(self._weightless, self._weightless_data, q, self._zero, x)


def _compiled_chain(dynamics) -> rigidbody.SerialChain | None:
    """The chain an observer may hand its compiled update whole: a NominalDynamics of a serial chain
    without friction (friction stays in Python, through `accel`/`accel_derivatives`)."""
    if isinstance(dynamics, NominalDynamics) and dynamics.friction is None:
        return dynamics.chain
    return None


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
        self.x = np.zeros(3 * n)  # [q̂, q̂̇, â], updated in place; `state` and q, qd, a are views of it
        self.state = self.x.reshape(3, n)
        self.q, self.qd, self.a = self.state

    def reset(self, y0: np.ndarray) -> None:
        """Start from the measured pose at rest, so nothing jumps on (re)activation."""
        self.q[:] = y0
        self.qd[:] = 0.0
        self.a[:] = 0.0

    def update(self, y: np.ndarray, tau_prev: np.ndarray, periods: int = 1) -> None:
        """Take y, measured `periods` periods after the last update, all of them under tau_prev."""
        raise NotImplementedError


class FiniteDifference(Observer):
    """No observer: q̂ = y, q̂̇ by backward difference, â = 0 (the NFTSMC baseline)."""

    name = "none"

    def __init__(self, n: int, dt: float):
        super().__init__(n)
        self.dt = dt

    def update(self, y, tau_prev, periods=1):
        self.qd[:] = (y - self.q) / (periods * self.dt)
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
        self.chain = _compiled_chain(dynamics)

    def update(self, y, tau_prev, periods=1):
        if self.chain is not None:
            han_eso_update(self.chain.links, self.chain.base_acc, self.state, np.asarray(tau_prev, float),
                           np.asarray(y, float), self.dt, *self.beta, self.alpha1, self.alpha2, self.delta,
                           periods)
            return
        coast_nominal(self.dyn, self.state, tau_prev, self.dt, periods)
        acc = self.dyn.accel(self.q, self.qd, tau_prev)
        han_eso_step(self.state, acc, np.asarray(y, float), self.dt, *self.beta, self.alpha1, self.alpha2, self.delta)


@kernel
def coast(state, acc, dt):
    """A period's prediction without a measurement: q̂, q̂̇ under q̈0 + â, â held (the ESOs' predict step)."""
    for j in range(acc.size):
        qdd = acc[j] + state[2, j]
        state[0, j] = state[0, j] + dt * state[1, j] + 0.5 * dt * dt * qdd  # the steps' order of operations
        state[1, j] += dt * qdd


def coast_nominal(dyn: Dynamics, state: np.ndarray, tau: np.ndarray, dt: float, periods: int) -> None:
    """`coast` over all but the last of `periods`, q̈0 from `dyn` (a model the compiled chain does not take)."""
    for _ in range(periods - 1):
        coast(state, dyn.accel(state[0], state[1], tau), dt)


@kernel
def han_eso_step(state, acc, y, dt, b1, b2, b3, alpha1, alpha2, delta):
    """Predict with the nominal model plus â over dt, then correct through fal of the error (`fal` in NumPy)."""
    for j in range(y.size):
        qdd = acc[j] + state[2, j]
        q = state[0, j] + dt * state[1, j] + 0.5 * dt * dt * qdd
        err = q - y[j]
        state[0, j] = q - dt * b1 * err
        state[1, j] += dt * qdd - dt * b2 * _fal(err, alpha1, delta)
        state[2, j] -= dt * b3 * _fal(err, alpha2, delta)


@kernel
def han_eso_update(links, base_acc, state, tau, y, dt, b1, b2, b3, alpha1, alpha2, delta, periods):
    """`han_eso_step` with the nominal q̈0 from hilctl.rigidbody's ABA, after coasting over the periods
    without a measurement: the whole update in one call."""
    acc = np.empty(y.size)
    for _ in range(periods - 1):
        rigidbody.aba(links, base_acc, state[0], state[1], tau, acc)
        coast(state, acc, dt)
    rigidbody.aba(links, base_acc, state[0], state[1], tau, acc)
    han_eso_step(state, acc, y, dt, b1, b2, b3, alpha1, alpha2, delta)


@kernel
def _fal(x, alpha, delta):
    return x / delta ** (1.0 - alpha) if abs(x) <= delta else np.sign(x) * abs(x) ** alpha


class EkfEso(Observer):
    """Extended Kalman filter over x = [q, q̇, a] (3n states, coupled through the nominal dynamics'
    Jacobian), a modelled as a random walk driven by white jerk noise; Joseph-form covariance update.
    The arithmetic is `ekf_step`, compiled; the tests check it against a textbook linear Kalman
    filter and against the plain NumPy form on the arm."""

    name = "ekf-eso"

    def __init__(self, dynamics: Dynamics, dt: float, omega0: float, measurement_std: float,
                 initial_std: tuple[float, float, float] = (1e-3, 1e-2, 1.0)):
        n = dynamics.n
        super().__init__(n)
        self.dyn, self.dt, self.n = dynamics, dt, n
        q3 = jerk_noise_q(jerk_density(omega0, measurement_std, dt), dt)
        self.Q = np.kron(q3, np.eye(n))
        self.r = measurement_std**2  # R = r·I
        self.P0 = np.diag(np.repeat(np.square(initial_std), n))
        self.P = self.P0.copy()
        # Fᵀ's blocks that do not depend on the state are set once; the kernel fills the four that do.
        self.Ft = np.eye(3 * n)
        self.Ft[2 * n:, :n] = 0.5 * dt * dt * np.eye(n)
        self.Ft[2 * n:, n:2 * n] = dt * np.eye(n)
        self._work = (np.zeros((3 * n, 3 * n)), np.zeros((3 * n, 3 * n)), np.zeros((n, 3 * n)), np.zeros((n, n)))
        self.chain = _compiled_chain(dynamics)

    def reset(self, y0):
        super().reset(y0)
        self.P[:] = self.P0

    def update(self, y, tau_prev, periods=1):
        if self.chain is not None:
            ekf_eso_update(self.chain.links, self.chain.base_acc, self.x, self.P, np.asarray(tau_prev, float),
                           np.asarray(y, float), self.Q, self.r, self.dt, self.Ft, *self._work, periods)
            return
        FP, Pm = self._work[:2]
        for _ in range(periods - 1):
            acc, j_q, j_v = self.dyn.accel_derivatives(self.q, self.qd, tau_prev)
            ekf_predict(self.x, self.P, acc, j_q, j_v, self.Q, self.dt, self.Ft, FP, Pm)
            self.P[:] = Pm
        acc, j_q, j_v = self.dyn.accel_derivatives(self.q, self.qd, tau_prev)
        ekf_step(self.x, self.P, acc, j_q, j_v, np.asarray(y, float), self.Q, self.r, self.dt, self.Ft, *self._work)


@kernel
def copy_into(dst, src):
    """dst[:, :] = src, as a loop: a slice assignment from an array compiles Numba's shape-mismatch error
    message formatting with it, seconds of a first run's compilation."""
    for r in range(dst.shape[0]):
        for c in range(dst.shape[1]):
            dst[r, c] = src[r, c]


@kernel
def ekf_eso_update(links, base_acc, x, P, tau, y, Q, r, dt, Ft, FP, Pm, Kt, L, periods):
    """`ekf_step` with q̈0 and its Jacobians from hilctl.rigidbody_derivatives at the previous
    estimate, after a prediction alone for each period without a measurement: the whole update in one
    call."""
    n = y.size
    acc = np.empty(n)
    jac = np.empty((3, n, n))
    # rigidbody_derivatives.aba_derivatives' four passes called here directly: one compiled module less to
    # build on the first run.
    mats, vecs, nn, b = np.empty((4, n + 1, 6, 6)), np.empty((13, n + 1, 6)), np.empty((3, n, n)), np.empty(n)
    args = (links, base_acc, x[:n], x[n:2 * n], tau, acc, jac[0], jac[1], jac[2], mats, vecs, nn[0], b, nn[1], nn[2])
    for p in range(periods):
        if p:
            copy_into(P, Pm)
        derivatives.forward(*args)
        derivatives.backward(*args)
        derivatives.solve(*args)
        derivatives.brackets(*args)
        ekf_predict(x, P, acc, jac[0], jac[1], Q, dt, Ft, FP, Pm)
    ekf_correct(x, P, y, r, FP, Pm, Kt, L)


@kernel
def ekf_step(x, P, acc, j_q, j_v, y, Q, r, dt, Ft, FP, Pm, Kt, L):
    """One EKF-ESO step in place: predict x and P with f and its Jacobian F (`ekf_predict`), correct with
    y (`ekf_correct`)."""
    ekf_predict(x, P, acc, j_q, j_v, Q, dt, Ft, FP, Pm)
    ekf_correct(x, P, y, r, FP, Pm, Kt, L)


@kernel
def ekf_predict(x, P, acc, j_q, j_v, Q, dt, Ft, FP, Pm):
    """The EKF-ESO's prediction in place: x ← f(x), Pm ← F P Fᵀ + Q (P itself is left as it was).

    f is the constant-acceleration step q⁺ = q + dt·q̇ + ½dt²(q̈0 + a), q̇⁺ = q̇ + dt(q̈0 + a), a⁺ = a, so
    F = [[I + ½dt²J_q, dt·I + ½dt²J_v, ½dt²I], [dt·J_q, I + dt·J_v, dt·I], [0, 0, I]].
    """
    m = x.size
    n = m // 3
    h = 0.5 * dt * dt
    for i in range(n):
        qdd = acc[i] + x[2 * n + i]
        x[i] += dt * x[n + i] + h * qdd
        x[n + i] += dt * qdd
    # Ft = Fᵀ: the products below then run along contiguous rows, as updates rather than reductions.
    for i in range(n):
        for j in range(n):
            d = 1.0 if i == j else 0.0
            Ft[j, i] = d + h * j_q[i, j]
            Ft[n + j, i] = dt * d + h * j_v[i, j]
            Ft[j, n + i] = dt * j_q[i, j]
            Ft[n + j, n + i] = d + dt * j_v[i, j]
    # P⁻ = F P Fᵀ + Q, as FP = F·P, then P⁻ = FP·Fᵀ + Q. F's a-columns hold one entry a row (½dt² or dt,
    # k = 2n + i mod n below), its a-rows are the identity's: the products skip what is zero in F.
    for i in range(2 * n):
        for j in range(m):
            FP[i, j] = 0.0
        for k in range(2 * n):
            f = Ft[k, i]
            for j in range(m):
                FP[i, j] += f * P[k, j]
        k = 2 * n + i % n
        f = Ft[k, i]
        for j in range(m):
            FP[i, j] += f * P[k, j]
    for i in range(2 * n, m):
        for j in range(m):
            FP[i, j] = P[i, j]
    for i in range(m):
        for j in range(2 * n):
            Pm[i, j] = Q[i, j]
        for k in range(2 * n):
            f = FP[i, k]
            for j in range(2 * n):
                Pm[i, j] += f * Ft[k, j]
        for j in range(2 * n):
            k = 2 * n + j % n
            Pm[i, j] += FP[i, k] * Ft[k, j]
        for j in range(2 * n, m):
            Pm[i, j] = FP[i, j] + Q[i, j]


@kernel
def ekf_correct(x, P, y, r, FP, Pm, Kt, L):
    """The EKF-ESO's correction in place, from the prior x and Pm = P⁻: x and P the posterior. With
    H = [I 0 0] and R = r·I, P⁻Hᵀ is P⁻'s first n columns and every product with K is 3n×n×3n, not (3n)³."""
    n, m = y.size, x.size
    # K = P⁻Hᵀ S⁻¹ with S = P⁻[:n, :n] + r·I = L·Lᵀ (Cholesky): Kᵀ = S⁻¹·P⁻[:n, :].
    derivatives.cholesky(Pm, r, L)
    for i in range(n):
        for c in range(m):
            Kt[i, c] = Pm[i, c]
    derivatives.cholesky_solve(L, Kt)
    innovation = y - x[:n]
    for k in range(n):
        for j in range(m):
            x[j] += innovation[k] * Kt[k, j]
    # Joseph form P = (I − KH) P⁻ (I − KH)ᵀ + r·K·Kᵀ: FP = P⁻ − K·P⁻[:n, :], then P = FP − FP[:, :n]·Kᵀ + r·K·Kᵀ.
    for i in range(m):
        for j in range(m):
            FP[i, j] = Pm[i, j]
        for k in range(n):
            f = Kt[k, i]
            for j in range(m):
                FP[i, j] -= f * Pm[k, j]
    for i in range(m):
        for j in range(m):
            P[i, j] = FP[i, j]
        for k in range(n):
            f = r * Kt[k, i] - FP[i, k]
            for j in range(m):
                P[i, j] += f * Kt[k, j]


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
        self.chain = _compiled_chain(dynamics)

    def update(self, y, tau_prev, periods=1):
        if self.chain is not None:
            kf_eso_update(self.chain.links, self.chain.base_acc, self.state, np.asarray(tau_prev, float),
                          np.asarray(y, float), self.dt, self.gain, periods)
            return
        coast_nominal(self.dyn, self.state, tau_prev, self.dt, periods)
        acc = self.dyn.accel(self.q, self.qd, tau_prev)
        kf_eso_step(self.state, acc, np.asarray(y, float), self.dt, self.gain)


@kernel
def kf_eso_step(state, acc, y, dt, gain):
    """Predict with the nominal model plus â over dt, correct with the constant gain."""
    for j in range(y.size):
        qdd = acc[j] + state[2, j]
        q = state[0, j] + dt * state[1, j] + 0.5 * dt * dt * qdd
        v = state[1, j] + dt * qdd
        innovation = y[j] - q
        state[0, j] = q + gain[0] * innovation
        state[1, j] = v + gain[1] * innovation
        state[2, j] += gain[2] * innovation


@kernel
def kf_eso_update(links, base_acc, state, tau, y, dt, gain, periods):
    """`kf_eso_step` with the nominal q̈0 from hilctl.rigidbody's ABA, after coasting over the periods
    without a measurement (the constant gain stays: the steady state's): the whole update in one call."""
    acc = np.empty(y.size)
    for _ in range(periods - 1):
        rigidbody.aba(links, base_acc, state[0], state[1], tau, acc)
        coast(state, acc, dt)
    rigidbody.aba(links, base_acc, state[0], state[1], tau, acc)
    kf_eso_step(state, acc, y, dt, gain)
