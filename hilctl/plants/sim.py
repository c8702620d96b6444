"""The simulated arm: the 'true' Pinocchio model with joint friction and an external disturbance,
integrated with fixed-step RK4 under a zero-order hold on τ, measured with seeded noise."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from hilctl.model import Robot


class SimPlant:
    has_truth = True

    def __init__(
        self,
        robot: Robot,
        dt: float,
        substeps: int,
        disturbance: Callable[[float], np.ndarray],
        viscous: np.ndarray,
        coulomb: np.ndarray,
        coulomb_velocity: float,
        noise_std: float,
        quantization: float,
        rng: np.random.Generator,
        q0: np.ndarray,
        v0: np.ndarray,
    ):
        self.model, self.data = robot.true, robot.true.createData()
        self.nominal, self.nominal_data = robot.nominal, robot.nominal.createData()
        self.dt, self.h = dt, dt / substeps
        self.substeps = substeps
        self.disturbance = disturbance
        self.viscous, self.coulomb = np.asarray(viscous, float), np.asarray(coulomb, float)
        self.coulomb_velocity = coulomb_velocity
        self.noise_std, self.quantization = noise_std, quantization
        self.rng = rng
        self.q, self.v = np.array(q0, float), np.array(v0, float)
        self.t = 0.0
        self.tau = np.zeros(robot.n)

    def friction(self, v: np.ndarray) -> np.ndarray:
        # tanh instead of sign keeps the ODE smooth enough for a fixed-step integrator.
        return self.viscous * v + self.coulomb * np.tanh(v / self.coulomb_velocity)

    def accel(self, t: float, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        return pin.aba(self.model, self.data, q, v, tau + self.disturbance(t) - self.friction(v))

    def _rk4(self, tau: np.ndarray) -> None:
        h, t, q, v = self.h, self.t, self.q, self.v
        a1 = self.accel(t, q, v, tau)
        v2 = v + 0.5 * h * a1
        a2 = self.accel(t + 0.5 * h, q + 0.5 * h * v, v2, tau)
        v3 = v + 0.5 * h * a2
        a3 = self.accel(t + 0.5 * h, q + 0.5 * h * v2, v3, tau)
        v4 = v + h * a3
        a4 = self.accel(t + h, q + h * v3, v4, tau)
        self.q = q + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
        self.v = v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        self.t = t + h

    def measure(self) -> np.ndarray:
        y = self.q + self.rng.normal(0.0, self.noise_std, self.q.shape) if self.noise_std > 0 else self.q.copy()
        if self.quantization > 0:
            y = np.round(y / self.quantization) * self.quantization
        return y

    def start(self) -> np.ndarray:
        return self.measure()

    @property
    def measured_under(self) -> np.ndarray:
        """The torque the last measurement's state evolved under: the one just held."""
        return self.tau

    def exchange(self, tau: np.ndarray) -> np.ndarray:
        """Hold τ over one control period, then return the measurement at the period's end."""
        self.tau = np.array(tau, float)
        for _ in range(self.substeps):
            self._rk4(self.tau)
        return self.measure()

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, d) now; d is the lumped disturbance in the nominal model's terms,
        d = M0(q)·q̈ + n0(q, q̇) − τ, with q̈ the true acceleration under the τ held last."""
        qdd = self.accel(self.t, self.q, self.v, self.tau)
        d = pin.rnea(self.nominal, self.nominal_data, self.q, self.v, qdd) - self.tau
        return self.q, self.v, d

    def stop(self) -> None:
        """A simulated arm has no motors to disable."""
