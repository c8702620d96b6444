"""Excitation trajectories for identification: a finite Fourier series per joint (math only, no I/O).

    q_j(t) = q0_j + c_j + Σ_l [a_jl/(ω l)·sin(ω l t) − b_jl/(ω l)·cos(ω l t)],   l = 1 … L

periodic in T = 2π/ω, so a run of whole periods ends where it started. It starts (and ends) at rest:
q̇(0) = Σ_l a_jl = 0 and q̈(0) = ω·Σ_l l·b_jl = 0 are imposed on the coefficients, and c_j makes
q(0) = q0. The coefficients are chosen to make the base-parameter regressor well conditioned: the
criterion is the condition number of Y_b stacked over one period (the regressor the estimate inverts),
minimised by a seeded random search and a shrinking local search, every candidate first scaled to sit
inside the joint limits with margin (positions, velocities, and the nominal model's torques).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hilctl.identification import BaseParameters, stacked_regressor


class FourierTrajectory:
    """The reference of an identification run: displacements from the start pose q0 (set by the loop's
    start_from, like BlendFromPose; `design_q0` until then)."""

    def __init__(self, omega: float, a: np.ndarray, b: np.ndarray, design_q0: np.ndarray):
        self.omega = float(omega)
        self.a, self.b = at_rest(np.asarray(a, float), np.asarray(b, float))
        self.l = np.arange(1, self.a.shape[1] + 1)
        self.c = np.sum(self.b / (self.omega * self.l), axis=1)
        self.q0 = np.array(design_q0, dtype=float)

    @property
    def period(self) -> float:
        return 2 * np.pi / self.omega

    def start_from(self, q0: np.ndarray) -> None:
        self.q0 = np.array(q0, dtype=float)

    def displacement(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q − q0, q̇, q̈) at times t (shape (T,)), each (T, n)."""
        wl = self.omega * self.l
        arg = np.multiply.outer(np.atleast_1d(t), wl)  # (T, L)
        s, c = np.sin(arg), np.cos(arg)
        q = s @ (self.a / wl).T - c @ (self.b / wl).T + self.c
        v = c @ self.a.T + s @ self.b.T
        acc = -s @ (self.a * wl).T + c @ (self.b * wl).T
        return q, v, acc

    def sample(self, t: float) -> np.ndarray:
        q, v, a = self.displacement(np.array([t]))
        return np.vstack([q[0] + self.q0, v[0], a[0]])

    def scaled(self, factor: np.ndarray) -> FourierTrajectory:
        """The same shape with each joint's motion scaled by factor_j."""
        f = np.asarray(factor, float)[:, None]
        return FourierTrajectory(self.omega, self.a * f, self.b * f, self.q0)


def at_rest(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest coefficients with Σ_l a_l = 0 and Σ_l l·b_l = 0 (orthogonal projections)."""
    order = np.arange(1, a.shape[1] + 1, dtype=float)
    a = a - a.mean(axis=1, keepdims=True)
    b = b - np.outer(b @ order, order) / (order @ order)
    return a, b


@dataclass(frozen=True)
class Bounds:
    """What an excitation must stay inside: joint position range (absolute), |q̇| and |τ| per joint."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray


POSITION_MARGIN = 0.05  # of each joint's range, kept clear at both ends


def limit_bounds(q0, q_min, q_max, v_max, tau_max, amplitude: float, speed: float, torque_margin: float) -> Bounds:
    """The safety limits with margin: positions within `amplitude` of the start pose q0 and 5 % of the
    range clear of either end, |q̇| ≤ speed·v_max, |τ| ≤ (1 − torque_margin)·τ_max (the true arm may be
    heavier than the model that predicts τ)."""
    q0, q_min, q_max = (np.asarray(x, float) for x in (q0, q_min, q_max))
    span = q_max - q_min
    return Bounds(np.maximum(q_min + POSITION_MARGIN * span, q0 - amplitude),
                  np.minimum(q_max - POSITION_MARGIN * span, q0 + amplitude),
                  speed * np.asarray(v_max, float), (1 - torque_margin) * np.asarray(tau_max, float))


def sample_times(traj: FourierTrajectory, count: int) -> np.ndarray:
    return np.linspace(0.0, traj.period, count, endpoint=False)


def nominal_torque(model: pin.Model, q: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    data = model.createData()
    return np.stack([pin.rnea(model, data, q[k], v[k], a[k]) for k in range(len(q))])


def fit_into(traj: FourierTrajectory, model: pin.Model, bounds: Bounds, count: int = 1000) -> FourierTrajectory | None:
    """The trajectory scaled per joint so that positions and velocities just fit; then scaled down as a
    whole until the nominal torque fits. None if even a small motion would break a torque limit."""
    t = sample_times(traj, count)
    dq, v, _ = traj.displacement(t)
    room_up, room_down = bounds.q_max - traj.q0, traj.q0 - bounds.q_min
    if np.any(room_up <= 0) or np.any(room_down <= 0):
        return None  # the start pose itself is outside the shrunk range
    with np.errstate(divide="ignore"):
        fits = np.minimum.reduce([room_up / np.max(dq, axis=0).clip(1e-12), room_down / np.max(-dq, axis=0).clip(1e-12),
                                  bounds.v_max / np.max(np.abs(v), axis=0).clip(1e-12)])
    scaled = traj.scaled(0.98 * fits)  # 2 %: what the grid's samples may miss between them
    for _ in range(30):
        dq, v, a = scaled.displacement(t)
        tau = nominal_torque(model, dq + scaled.q0, v, a)
        if np.all(np.abs(tau) <= bounds.tau_max):
            return scaled
        scaled = scaled.scaled(np.full(len(fits), 0.8))
    return None


def within(traj: FourierTrajectory, model: pin.Model, bounds: Bounds, count: int = 2000) -> list[str]:
    """What breaks a bound on a fine grid over one period (empty when nothing does)."""
    t = sample_times(traj, count)
    dq, v, a = traj.displacement(t)
    q = dq + traj.q0
    tau = nominal_torque(model, q, v, a)
    out = []
    for j in range(q.shape[1]):
        if q[:, j].min() < bounds.q_min[j] or q[:, j].max() > bounds.q_max[j]:
            out.append(f"joint {j + 1}: position {q[:, j].min():.3f}…{q[:, j].max():.3f} rad outside "
                       f"{bounds.q_min[j]:.3f}…{bounds.q_max[j]:.3f}")
        if np.abs(v[:, j]).max() > bounds.v_max[j]:
            out.append(f"joint {j + 1}: |q̇| {np.abs(v[:, j]).max():.3f} rad/s over {bounds.v_max[j]:.3f}")
        if np.abs(tau[:, j]).max() > bounds.tau_max[j]:
            out.append(f"joint {j + 1}: |τ| {np.abs(tau[:, j]).max():.2f} N·m over {bounds.tau_max[j]:.2f}")
    return out


def condition_number(traj: FourierTrajectory, model: pin.Model, base: BaseParameters, coulomb_velocity: float,
                     count: int = 60) -> float:
    """The criterion: cond(Y_b) over `count` samples of one period."""
    t = sample_times(traj, count)
    dq, v, a = traj.displacement(t)
    Y = base.reduce(stacked_regressor(model, dq + traj.q0, v, a, coulomb_velocity))
    return float(np.linalg.cond(Y.reshape(-1, base.count)))


@dataclass(frozen=True)
class Design:
    trajectory: FourierTrajectory
    condition: float
    evaluated: int  # candidates whose condition number was computed


def design_excitation(model: pin.Model, base: BaseParameters, q0: np.ndarray, bounds: Bounds, period_s: float,
                      harmonics: int, coulomb_velocity: float, rng: np.random.Generator,
                      candidates: int = 40, refinements: int = 60) -> Design:
    """The best of `candidates` random coefficient sets, then `refinements` local perturbations of the
    best with a step that shrinks when one fails; every candidate fitted into the bounds first."""
    n, omega = model.nv, 2 * np.pi / period_s
    best, best_cond, evaluated = None, np.inf, 0

    def score(a, b):
        nonlocal evaluated
        fitted = fit_into(FourierTrajectory(omega, a, b, q0), model, bounds)
        if fitted is None:
            return None, np.inf
        evaluated += 1
        return fitted, condition_number(fitted, model, base, coulomb_velocity)

    for _ in range(candidates):
        traj, cond = score(rng.normal(size=(n, harmonics)), rng.normal(size=(n, harmonics)))
        if cond < best_cond:
            best, best_cond = traj, cond
    if best is None:
        raise ValueError("no excitation fits the limits from this start pose (even a small motion breaks a "
                         "torque limit, or the pose is outside the position range less its margin)")
    step = 0.3
    for _ in range(refinements):
        scale = np.abs(best.a).max() + np.abs(best.b).max()
        traj, cond = score(best.a + step * scale * rng.normal(size=best.a.shape),
                           best.b + step * scale * rng.normal(size=best.b.shape))
        if cond < best_cond:
            best, best_cond = traj, cond
        else:
            step *= 0.9
    return Design(best, best_cond, evaluated)
