"""The simulated arm: the 'true' Pinocchio model with joint friction and an external disturbance,
integrated with fixed-step RK4 under a zero-order hold on τ, measured with seeded noise.

A serial chain of revolute joints (both shipped arms) is integrated in compiled code, the dynamics
hilctl.rigidbody's (held to Pinocchio's by tests/test_rigidbody.py): one call a period. Any other model
(`rigidbody.UnsupportedModel`), or `compiled=False`, takes the same steps with Pinocchio's ABA called
from Python, as before."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from hilctl import rigidbody
from hilctl.disturbance import Disturbance
from hilctl.jit import kernel
from hilctl.model import Robot


class SimPlant:
    """State x = [q; q̇] (views `q`, `v`). A period is one compiled call (`rk4_periods`: the stages'
    arithmetic, `rk4_stage` and `rk4_finish`, around hilctl.rigidbody's ABA) where the model is a serial
    revolute chain, else the same kernels around Pinocchio's ABA (`compiled` says which); `accel` is the
    same dynamics in plain NumPy and Pinocchio, for tests and reference."""

    has_truth = True
    torque_lag = 1  # measured_under is the command one cycle before (the one just held): see hilctl.replay
    NOISE_BLOCK = 1024  # measurement noise is drawn this many samples at a time: the same stream, fewer calls

    def __init__(
        self,
        robot: Robot,
        dt: float,
        substeps: int,
        disturbance: Disturbance,
        viscous: np.ndarray,
        coulomb: np.ndarray,
        coulomb_velocity: float,
        noise_std: float,
        quantization: float,
        rng: np.random.Generator,
        q0: np.ndarray,
        v0: np.ndarray,
        compiled: bool | None = None,
    ):
        """compiled: None, compiled dynamics where the model allows them (else Pinocchio's); False,
        Pinocchio's always; True, compiled or UnsupportedModel."""
        n = robot.n
        self.model, self.data = robot.true, robot.true.createData()
        self.nominal, self.nominal_data = robot.nominal, robot.nominal.createData()
        self.dt, self.h = dt, dt / substeps
        self.substeps = substeps
        self.disturbance = disturbance
        self.coulomb_velocity = coulomb_velocity
        self.noise_std, self.quantization = noise_std, quantization
        self.rng = rng
        # One work array for the compiled steps (fewer arguments to pass): rows q, q̇ (the state x),
        # the τ held, the four RK4 stage accelerations, the q, q̇, τ_total a stage is evaluated at, and
        # the disturbance and friction in that τ_total.
        self._work = np.zeros((12, n))
        self.x, self.tau, self._stages, self._inputs, _ = np.split(self._work, [2, 3, 7, 10])
        self.tau = self.tau[0]
        self.q, self.v = self.x
        self.q[:], self.v[:] = q0, v0
        self.t = 0.0
        self._terms = np.vstack([np.broadcast_to(viscous, n), np.broadcast_to(coulomb, n), disturbance.terms])
        self.viscous, self.coulomb = self._terms[0], self._terms[1]
        self._constants = np.array([self.h, coulomb_velocity, disturbance.decay, disturbance.scale])
        self._truth = np.zeros((3, n))
        self._y = np.zeros(n)
        self._noise, self._noise_at = np.zeros((0, n)), 0
        # No motors to report a fault, and every reading is fresh: nothing for supervision to find (empty,
        # so that its check of the stale counts costs a cycle nothing).
        self.faults: dict[int, str] = {}
        self.stale_cycles = np.zeros(0, int)
        self.compiled = False
        self.dynamics = "pinocchio (compiled=False)"  # which dynamics integrate the arm, and why, for a reader
        if compiled is not False:
            try:
                self._true_chain = rigidbody.SerialChain.of(self.model)
                self._nominal_chain = rigidbody.SerialChain.of(self.nominal)
                self.compiled, self.dynamics = True, "compiled (hilctl.rigidbody)"
            except rigidbody.UnsupportedModel as exc:
                if compiled:
                    raise
                self.dynamics = f"pinocchio ({exc})"
        self._zero_noise = np.zeros(n)
        self._memo = stage_memo(n)
        # Compile (or load) the integrator's kernels now, on a scratch copy: not in the first period of
        # an emulated arm that must answer a preflight, nor inside a run's first cycle.
        scratch = self._work.copy()
        rk4_stage(0, scratch[6], 0.0, scratch, self._terms, self._constants)
        rk4_finish(scratch[6], scratch, self._constants)
        if self.compiled:
            tc, nc = self._true_chain, self._nominal_chain
            rk4_periods(tc.links, tc.base_acc, scratch[2].copy(), 1, 0.0, scratch, self._terms, self._constants,
                        self._zero_noise, np.zeros(n), stage_memo(n))
            sim_truth(tc.links, tc.base_acc, nc.links, nc.base_acc, 0.0, scratch, self._terms, self._constants,
                      np.zeros((3, n)), stage_memo(n))

    def friction(self, v: np.ndarray) -> np.ndarray:
        # tanh instead of sign keeps the ODE smooth enough for a fixed-step integrator.
        return self.viscous * v + self.coulomb * np.tanh(v / self.coulomb_velocity)

    def accel(self, t: float, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return pin.aba(self.model, self.data, q, v, tau + self.disturbance(t) - self.friction(v))

    def _stage_inputs(self, stage: int, previous: np.ndarray) -> np.ndarray:
        rk4_stage(stage, previous, self.t, self._work, self._terms, self._constants)
        return self._inputs

    def _rk4(self) -> None:
        acc = self._stages[3]  # stage 0 has no previous stage
        for stage in range(4):
            q, v, tau = self._stage_inputs(stage, acc)
            acc = pin.aba(self.model, self.data, q, v, tau)
        rk4_finish(acc, self._work, self._constants)
        self.t += self.h

    def _next_noise(self) -> np.ndarray:
        if self.noise_std > 0:
            if self._noise_at == len(self._noise):
                self._noise = self.rng.normal(0.0, self.noise_std, (self.NOISE_BLOCK, self.q.size))
                self._noise_at = 0
            noise = self._noise[self._noise_at]
            self._noise_at += 1
            return noise
        return self._zero_noise

    def _quantize(self) -> np.ndarray:
        if self.quantization > 0:
            np.round(self._y / self.quantization, out=self._y)
            self._y *= self.quantization
        return self._y.copy()

    def measure(self) -> np.ndarray:
        np.add(self.q, self._next_noise(), out=self._y)  # + 0.0 without noise: q itself
        return self._quantize()

    def start(self) -> np.ndarray:
        self._memo[2][0] = np.nan  # a fresh run computes its first instant afresh
        return self.measure()

    @property
    def measured_under(self) -> np.ndarray:
        """The torque the last measurement's state evolved under: the one just held."""
        return self.tau

    def exchange(self, tau: np.ndarray) -> np.ndarray:
        """Hold τ over one control period, then return the measurement at the period's end."""
        if self.compiled:
            chain = self._true_chain
            self.t = rk4_periods(chain.links, chain.base_acc, tau, self.substeps, self.t, self._work, self._terms,
                                 self._constants, self._next_noise(), self._y, self._memo)
            if self.quantization > 0:
                return self._quantize()
            return self._y.copy()
        self.tau[:] = tau
        for _ in range(self.substeps):
            self._rk4()
        return self.measure()

    def truth(self) -> np.ndarray:
        """Rows (q, q̇, d) now; d is the lumped disturbance in the nominal model's terms,
        d = M0(q)·q̈ + n0(q, q̇) − τ, with q̈ the true acceleration under the τ held last."""
        if self.compiled:
            tc, nc = self._true_chain, self._nominal_chain
            sim_truth(tc.links, tc.base_acc, nc.links, nc.base_acc, self.t, self._work, self._terms,
                      self._constants, self._truth, self._memo)
            return self._truth
        q, v, tau = self._stage_inputs(0, self._stages[3])
        qdd = pin.aba(self.model, self.data, q, v, tau)
        self._truth[:2] = self.x
        np.subtract(pin.rnea(self.nominal, self.nominal_data, self.q, self.v, qdd), self.tau, out=self._truth[2])
        return self._truth

    def stop(self) -> None:
        """A simulated arm has no motors to disable."""


@kernel
def rk4_stage(stage, previous, t, work, terms, constants):
    """Into work's input rows, the (q, q̇, τ_total) at which RK4 stage `stage` (0–3) evaluates the arm's
    acceleration; `previous` is stage − 1's, kept in its stage row. τ_total = τ + d(t_s) − friction(q̇_s).

    work rows: q, q̇, τ, k1…k4, inputs q, q̇, τ_total, then the d and friction in that τ_total; terms rows:
    viscous, Coulomb, then the disturbance's A, ω, B, C, φ; constants: h, Coulomb smoothing velocity, the
    disturbance's λ and scale.
    """
    h, coulomb_velocity, decay, scale = constants
    if stage > 0:
        for j in range(work.shape[1]):
            work[2 + stage, j] = previous[j]
    c = 0.0 if stage == 0 else (0.5 * h if stage < 3 else h)
    ts = t + c
    for j in range(work.shape[1]):
        q, v = work[0, j], work[1, j]
        if stage == 0:
            qs, vs = q, v
        elif stage == 1:
            qs, vs = q + c * v, v + c * work[3, j]
        else:  # the stage's position moves with the previous stage's velocity
            v_prev = v + 0.5 * h * work[stage + 1, j]
            qs, vs = q + c * v_prev, v + c * work[stage + 2, j]
        d = scale * (terms[2, j] * np.sin(terms[3, j] * ts + terms[6, j]) + terms[4, j] * np.exp(-decay * ts)
                     + terms[5, j])
        f = terms[0, j] * vs + terms[1, j] * np.tanh(vs / coulomb_velocity)
        work[7, j], work[8, j], work[9, j], work[10, j], work[11, j] = qs, vs, work[2, j] + d - f, d, f


def stage_memo(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the last evaluation of a period's first instant leaves (`stage_inputs`): its transforms, the
    ABA's articulated inertias (`rigidbody.aba_at`'s workspace) and the t, q, q̇, d and friction it was
    at. Keyed by (t, q, q̇) bit for bit, so never stale; empty (NaN key) to begin with."""
    return np.empty((n, 6, 6)), rigidbody.aba_workspace(n), np.full(1 + 4 * n, np.nan)


@kernel
def stage_inputs(stage, previous, t, work, terms, constants, key):
    """`rk4_stage`, and for stage 0 the memo's key (`stage_memo`) kept or used: the ground truth evaluates
    stage 0 at a period's end, and the next period's stage 0 is the same instant under the next τ. Returns
    whether the stage's transforms and articulated inertias are to be computed; False where the memo
    already holds them (the inputs then made from its d and friction, the same values to the bit)."""
    n = work.shape[1]
    if stage == 0 and key[0] == t:
        same = True
        for j in range(n):
            if key[1 + j] != work[0, j] or key[1 + n + j] != work[1, j]:
                same = False
        if same:
            for j in range(n):
                d, f = key[1 + 2 * n + j], key[1 + 3 * n + j]
                work[7, j], work[8, j], work[9, j] = work[0, j], work[1, j], work[2, j] + d - f
            return False
    rk4_stage(stage, previous, t, work, terms, constants)
    if stage == 0:
        key[0] = t
        for j in range(n):
            key[1 + j], key[1 + n + j] = work[0, j], work[1, j]
            key[1 + 2 * n + j], key[1 + 3 * n + j] = work[10, j], work[11, j]
    return True


@kernel
def rk4_finish(last, work, constants):
    """x += h/6·(k1 + 2k2 + 2k3 + k4) for q (velocities) and q̇ (accelerations)."""
    h = constants[0]
    for j in range(work.shape[1]):
        work[6, j] = last[j]
    for j in range(work.shape[1]):
        v = work[1, j]
        v2 = v + 0.5 * h * work[3, j]
        v3 = v + 0.5 * h * work[4, j]
        v4 = v + h * work[5, j]
        work[0, j] = work[0, j] + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
        work[1, j] = v + h / 6.0 * (work[3, j] + 2.0 * work[4, j] + 2.0 * work[5, j] + work[6, j])


@kernel
def rk4_periods(links, base_acc, tau, steps, t, work, terms, constants, noise, y, memo):
    """τ held (into work's τ row), `steps` RK4 steps of the arm (hilctl.rigidbody's ABA at each stage,
    the same stage arithmetic as the Pinocchio path), then the measurement y = q + noise; returns the
    time after them."""
    h = constants[0]
    n = work.shape[1]
    for j in range(n):
        work[2, j] = tau[j]
    acc = np.empty(n)
    Xs = np.empty((n, 6, 6))
    ws = rigidbody.aba_workspace(n)
    memo_Xs, memo_ws, key = memo
    for _ in range(steps):
        for stage in range(4):
            X, W = (memo_Xs, memo_ws) if stage == 0 else (Xs, ws)
            fresh = stage_inputs(stage, acc, t, work, terms, constants, key)
            if fresh:
                rigidbody.forward_kinematics(links, work[7], X)
            rigidbody.aba_at(links, base_acc, X, work[8], work[9], acc, W, fresh)
        rk4_finish(acc, work, constants)
        t += h
    for j in range(y.size):
        y[j] = work[0, j] + noise[j]
    return t


@kernel
def sim_truth(links, base_acc, nominal_links, nominal_base_acc, t, work, terms, constants, truth, memo):
    """Rows (q, q̇, d): d = RNEA0(q, q̇, q̈) − τ with q̈ the true arm's acceleration now, under the τ held
    (`stage_inputs`: its evaluation left in `memo` for the next period's first stage)."""
    n = work.shape[1]
    acc = np.empty(n)
    Xs, ws, key = memo
    for stage in range(1):  # stage 0, as a run-time integer: a literal 0 would compile stage_inputs once more
        fresh = stage_inputs(stage, acc, t, work, terms, constants, key)
    if fresh:
        rigidbody.forward_kinematics(links, work[7], Xs)
    rigidbody.aba_at(links, base_acc, Xs, work[8], work[9], acc, ws, fresh)
    for j in range(n):
        truth[0, j], truth[1, j] = work[0, j], work[1, j]
    # The true arm's transforms at q: the nominal model's too, where the two differ in mass alone.
    if not rigidbody.same_kinematics(links, nominal_links):
        Xs = np.empty((n, 6, 6))
        rigidbody.forward_kinematics(nominal_links, work[0], Xs)
    rigidbody.rnea_at(nominal_links, nominal_base_acc, Xs, work[1], acc, truth[2])
    for j in range(n):
        truth[2, j] -= work[2, j]
