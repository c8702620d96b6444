"""The simulated arm: the 'true' Pinocchio model with joint friction and an external disturbance,
integrated with fixed-step RK4 under a zero-order hold on τ, measured with seeded noise."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from hilctl.disturbance import Disturbance
from hilctl.jit import kernel
from hilctl.model import Robot


class SimPlant:
    """State x = [q; q̇] (views `q`, `v`). The arithmetic between Pinocchio's ABA calls is compiled
    (`rk4_stage`, `rk4_finish`); `accel` is the same dynamics in plain NumPy, for tests and reference."""

    has_truth = True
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
    ):
        n = robot.n
        self.model, self.data = robot.true, robot.true.createData()
        self.nominal, self.nominal_data = robot.nominal, robot.nominal.createData()
        self.dt, self.h = dt, dt / substeps
        self.substeps = substeps
        self.disturbance = disturbance
        self.friction_terms = np.array([viscous, coulomb], dtype=float).reshape(2, n)
        self.viscous, self.coulomb = self.friction_terms
        self.coulomb_velocity = coulomb_velocity
        self.noise_std, self.quantization = noise_std, quantization
        self.rng = rng
        self.x = np.zeros((2, n))
        self.q, self.v = self.x
        self.q[:], self.v[:] = q0, v0
        self.t = 0.0
        self.tau = np.zeros(n)
        self._stages = np.zeros((4, n))  # RK4 stage accelerations
        self._inputs = np.zeros((3, n))  # q, q̇, τ of the stage being evaluated
        self._truth = np.zeros((3, n))
        self._y = np.zeros(n)
        self._noise, self._noise_at = np.zeros((0, n)), 0

    def friction(self, v: np.ndarray) -> np.ndarray:
        # tanh instead of sign keeps the ODE smooth enough for a fixed-step integrator.
        return self.viscous * v + self.coulomb * np.tanh(v / self.coulomb_velocity)

    def accel(self, t: float, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return pin.aba(self.model, self.data, q, v, tau + self.disturbance(t) - self.friction(v))

    def _stage_inputs(self, stage: int, previous: np.ndarray) -> np.ndarray:
        d = self.disturbance
        rk4_stage(stage, previous, self.t, self.h, self.x, self.tau, self._stages, self._inputs,
                  self.friction_terms, self.coulomb_velocity, d.terms, d.decay, d.scale)
        return self._inputs

    def _rk4(self) -> None:
        acc = self._stages[3]  # stage 0 has no previous stage
        for stage in range(4):
            q, v, tau = self._stage_inputs(stage, acc)
            acc = pin.aba(self.model, self.data, q, v, tau)
        rk4_finish(acc, self.h, self.x, self._stages)
        self.t += self.h

    def measure(self) -> np.ndarray:
        if self.noise_std > 0:
            if self._noise_at == len(self._noise):
                self._noise = self.rng.normal(0.0, self.noise_std, (self.NOISE_BLOCK, self.q.size))
                self._noise_at = 0
            noise = self._noise[self._noise_at]
            self._noise_at += 1
            np.add(self.q, noise, out=self._y)
        else:
            self._y[:] = self.q
        if self.quantization > 0:
            np.round(self._y / self.quantization, out=self._y)
            self._y *= self.quantization
        return self._y.copy()

    def start(self) -> np.ndarray:
        return self.measure()

    @property
    def measured_under(self) -> np.ndarray:
        """The torque the last measurement's state evolved under: the one just held."""
        return self.tau

    def exchange(self, tau: np.ndarray) -> np.ndarray:
        """Hold τ over one control period, then return the measurement at the period's end."""
        self.tau[:] = tau
        for _ in range(self.substeps):
            self._rk4()
        return self.measure()

    def truth(self) -> np.ndarray:
        """Rows (q, q̇, d) now; d is the lumped disturbance in the nominal model's terms,
        d = M0(q)·q̈ + n0(q, q̇) − τ, with q̈ the true acceleration under the τ held last."""
        q, v, tau = self._stage_inputs(0, self._stages[3])
        qdd = pin.aba(self.model, self.data, q, v, tau)
        self._truth[:2] = self.x
        np.subtract(pin.rnea(self.nominal, self.nominal_data, self.q, self.v, qdd), self.tau, out=self._truth[2])
        return self._truth

    def stop(self) -> None:
        """A simulated arm has no motors to disable."""


@kernel
def rk4_stage(stage, previous, t, h, x, tau, stages, inputs, friction, coulomb_velocity, terms, decay, scale):
    """Into `inputs`, the (q, q̇, τ_total) at which RK4 stage `stage` (0–3) evaluates the arm's acceleration;
    `previous` is stage − 1's acceleration, kept in stages[stage − 1]. τ_total = τ + d(t_s) − friction(q̇_s)."""
    n = tau.size
    if stage > 0:
        stages[stage - 1, :] = previous
    c = 0.0 if stage == 0 else (0.5 * h if stage < 3 else h)
    ts = t + c
    for j in range(n):
        q, v = x[0, j], x[1, j]
        if stage == 0:
            qs, vs = q, v
        elif stage == 1:
            qs, vs = q + c * v, v + c * stages[0, j]
        else:  # the stage's position moves with the previous stage's velocity
            v_prev = v + 0.5 * h * stages[stage - 2, j]
            qs, vs = q + c * v_prev, v + c * stages[stage - 1, j]
        d = scale * (terms[0, j] * np.sin(terms[1, j] * ts) + terms[2, j] * np.exp(-decay * ts) + terms[3, j])
        f = friction[0, j] * vs + friction[1, j] * np.tanh(vs / coulomb_velocity)
        inputs[0, j], inputs[1, j], inputs[2, j] = qs, vs, tau[j] + d - f


@kernel
def rk4_finish(last, h, x, stages):
    """x += h/6·(k1 + 2k2 + 2k3 + k4) for q (velocities) and q̇ (accelerations)."""
    stages[3, :] = last
    for j in range(x.shape[1]):
        v = x[1, j]
        v2 = v + 0.5 * h * stages[0, j]
        v3 = v + 0.5 * h * stages[1, j]
        v4 = v + h * stages[2, j]
        x[0, j] = x[0, j] + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
        x[1, j] = v + h / 6.0 * (stages[0, j] + 2.0 * stages[1, j] + 2.0 * stages[2, j] + stages[3, j])
