"""Dynamic identification of an arm: the torque regressor, its base parameters and their weighted
least-squares estimate (math only, no I/O).

The arm's torque is linear in its parameters, τ = Y(q, q̇, q̈)·φ, with φ per joint i (in this order):
Pinocchio's ten inertial parameters of body i about joint i's frame (m, m·c, the rotational inertia
about the frame's origin: Ixx, Ixy, Iyy, Ixz, Iyz, Izz), then, per joint, the reflected rotor inertia
(armature) Ia, viscous friction Fv and Coulomb friction Fc:

    τ_j = [Y_inertial·φ_inertial]_j + Ia_j·q̈_j + Fv_j·q̇_j + Fc_j·σ(q̇_j)

with σ a sign smoothed over `coulomb_velocity` (tanh), which the nominal model's friction uses too.
Many columns of Y are zero or linear combinations of others on every trajectory (a link's inertia
about an axis it never turns about, the base's mass). The *base parameters* β = K·φ are the
combinations that do change torque: QR with column pivoting of Y stacked over random states finds
them, and Y·φ = Y_b·β for every state, Y_b being the pivoted independent columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.linalg
import scipy.optimize
import scipy.signal

INERTIAL = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
PER_JOINT = ("Ia", "Fv", "Fc")  # armature, viscous, Coulomb
RANK_TOLERANCE = 1e-8  # |R_ii| / |R_00| below this: a dependent column (the regressor's values are O(1)-O(100))


def parameter_names(joint_names: tuple[str, ...]) -> list[str]:
    names = [f"{j}.{p}" for j in joint_names for p in INERTIAL]
    return names + [f"{j}.{p}" for p in PER_JOINT for j in joint_names]


def standard_parameters(model: pin.Model, viscous: np.ndarray, coulomb: np.ndarray) -> np.ndarray:
    """φ of a Pinocchio model (its inertias and armature) with the given joint friction."""
    inertial = [model.inertias[i].toDynamicParameters() for i in range(1, model.njoints)]
    return np.concatenate([*inertial, np.asarray(model.armature, float), np.broadcast_to(viscous, model.nv),
                           np.broadcast_to(coulomb, model.nv)])


def smooth_sign(v: np.ndarray, coulomb_velocity: float) -> np.ndarray:
    return np.tanh(np.asarray(v) / coulomb_velocity)


def regressor(model: pin.Model, data: pin.Data, q, v, a, coulomb_velocity: float, sign=None) -> np.ndarray:
    """Y(q, q̇, q̈), nv × (10·nv + 3·nv). sign: the Coulomb columns' values instead of σ(q̇) (filtered data)."""
    inertial = pin.computeJointTorqueRegressor(model, data, q, v, a)
    sign = smooth_sign(v, coulomb_velocity) if sign is None else sign
    return np.hstack([inertial, np.diag(a), np.diag(v), np.diag(sign)])


def stacked_regressor(model: pin.Model, q: np.ndarray, v: np.ndarray, a: np.ndarray,
                      coulomb_velocity: float, sign: np.ndarray | None = None) -> np.ndarray:
    """Y over N states (rows of q, v, a), shape (N, nv, p): sample k's joint j torque is [k, j, :]·φ.
    sign: (N, nv) values of the Coulomb columns (Samples.coulomb), else σ(q̇) of v."""
    data = model.createData()
    return np.stack([regressor(model, data, q[k], v[k], a[k], coulomb_velocity, None if sign is None else sign[k])
                     for k in range(len(q))])


@dataclass(frozen=True)
class BaseParameters:
    """β = K·φ; `columns` are the independent columns of Y (Y_b = Y[..., columns]), `names` say them."""

    columns: np.ndarray  # (r,) indices into φ
    K: np.ndarray  # (r, p)
    names: list[str]

    @property
    def count(self) -> int:
        return len(self.columns)

    def of(self, phi: np.ndarray) -> np.ndarray:
        return self.K @ phi

    def reduce(self, Y: np.ndarray) -> np.ndarray:
        return Y[..., self.columns]


def random_states(model: pin.Model, rng: np.random.Generator, count: int) -> tuple[np.ndarray, ...]:
    """States spread over the joints' range (a joint limit of ±2π or more is taken as a full turn)."""
    lo = np.maximum(np.asarray(model.lowerPositionLimit), -np.pi)
    hi = np.minimum(np.asarray(model.upperPositionLimit), np.pi)
    q = rng.uniform(lo, hi, (count, model.nv))
    return q, rng.normal(0.0, 1.0, (count, model.nv)), rng.normal(0.0, 1.0, (count, model.nv))


def base_parameters(model: pin.Model, joint_names: tuple[str, ...], coulomb_velocity: float,
                    rng: np.random.Generator, samples: int = 100) -> BaseParameters:
    """The base parameters of the model's kinematics, by QR with column pivoting of the regressor
    stacked over random states: Y·P = Q·[R11 R12], the first r pivoted columns independent, and
    Y_d = Y_b·R11⁻¹R12, so Y·φ = Y_b·(φ_b + R11⁻¹R12·φ_d)."""
    q, v, a = random_states(model, rng, samples)
    Y = stacked_regressor(model, q, v, a, coulomb_velocity).reshape(samples * model.nv, -1)
    _, R, perm = scipy.linalg.qr(Y, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    rank = int(np.sum(diag > RANK_TOLERANCE * diag[0]))
    independent, dependent = perm[:rank], perm[rank:]
    beta_d = scipy.linalg.solve_triangular(R[:rank, :rank], R[:rank, rank:])
    K = np.zeros((rank, Y.shape[1]))
    K[np.arange(rank), independent] = 1.0
    K[:, dependent] = beta_d
    order = np.argsort(independent)  # the base parameters in φ's order, which reads better
    all_names = parameter_names(joint_names)
    names = []
    for i in order:
        extra = [f"{c:+.3g}·{all_names[d]}" for c, d in zip(K[i, dependent], dependent, strict=True) if abs(c) > 1e-9]
        names.append(all_names[independent[i]] + (" " + " ".join(extra) if extra else ""))
    return BaseParameters(independent[order], K[order], names)


@dataclass(frozen=True)
class Estimate:
    beta: np.ndarray  # base parameters
    std: np.ndarray  # their standard deviations
    joint_sigma: np.ndarray  # each joint's residual standard deviation (N·m): the weights were 1/σ_j
    residual_rms: np.ndarray  # per joint, N·m
    torque_rms: np.ndarray  # per joint, of the measured torque
    condition: float  # of the weighted base regressor
    information: np.ndarray  # Cov(β)⁻¹


def weighted_least_squares(Yb: np.ndarray, tau: np.ndarray) -> Estimate:
    """β minimising Σ_j ‖(τ_j − Y_b,j·β)/σ_j‖², σ_j the joint's residual standard deviation from an
    ordinary least-squares pass, then from the weighted one (joints with large torques and errors would
    otherwise drown the wrist).
    Yb: (N, nv, r), tau: (N, nv). Cov(β) = (Wᵀ W)⁻¹ for the weighted regressor W (unit weighted noise)."""
    N, n, r = Yb.shape
    flat_Y, flat_tau = Yb.reshape(N * n, r), tau.reshape(N * n)
    beta = np.linalg.lstsq(flat_Y, flat_tau, rcond=None)[0]
    dof = max(N - r / n, 1.0)
    floor = 1e-12 * max(1.0, float(np.abs(tau).max()))  # noise-free data
    for _ in range(2):  # the weights from the ordinary fit, then once more from the weighted fit's residuals
        residual = tau - Yb @ beta
        sigma = np.maximum(np.sqrt(np.sum(residual**2, axis=0) / dof), floor)
        W = (Yb / sigma[None, :, None]).reshape(N * n, r)
        w_tau = (tau / sigma[None, :]).reshape(N * n)
        beta = np.linalg.lstsq(W, w_tau, rcond=None)[0]
    residual = tau - Yb @ beta
    weighted = residual / sigma
    scale = float(np.sum(weighted**2) / max(N * n - r, 1))  # ≈ 1 when the σ_j were right
    cov = scale * np.linalg.inv(W.T @ W)
    return Estimate(beta, np.sqrt(np.diag(cov)), sigma, np.sqrt(np.mean(residual**2, axis=0)),
                    np.sqrt(np.mean(tau**2, axis=0)), float(np.linalg.cond(W)), W.T @ W / scale)


def full_parameters(base: BaseParameters, beta: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """A full φ with K·φ = β, nearest the prior (e.g. the URDF's) in relative terms: minimises
    Σ ((φ_i − φ0_i)/s_i)² with s_i = |φ0_i| (plus a floor), so that each parameter moves in proportion
    to its size — a link 20 % heavier stays a body — and what the data cannot see (the null space of K)
    stays as the prior has it. The dynamics are the identified ones: Y·φ = Y_b·β."""
    floor = 1e-3 * max(float(np.abs(prior).max()), 1e-12)
    scale = np.abs(prior) + floor
    KD = base.K * scale
    return prior + scale * (np.linalg.pinv(KD) @ (beta - base.K @ prior))


def consistency_problems(phi: np.ndarray, joint_names: tuple[str, ...], tolerance: float = 1e-9) -> list[str]:
    """Why φ is not an arm's: a non-positive mass; an inertia about the centre of mass that is not
    positive semi-definite or breaks the triangle inequality (no body has Ixx > Iyy + Izz); a negative
    armature or friction coefficient. Empty when every check holds."""
    n = len(joint_names)
    problems = []
    for i, name in enumerate(joint_names):
        m, mc, rot = phi[10 * i], phi[10 * i + 1:10 * i + 4], phi[10 * i + 4:10 * i + 10]
        if not m > 0:
            problems.append(f"{name}: mass {m:.4g} kg is not positive")
            continue
        c = mc / m
        ixx, ixy, iyy, ixz, iyz, izz = rot
        origin = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        about_com = origin - m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))  # parallel-axis theorem
        moments = np.linalg.eigvalsh(about_com)
        slack = tolerance * max(1.0, float(np.abs(moments).max()))
        if moments[0] < -slack:
            problems.append(f"{name}: inertia about the centre of mass has a negative principal moment "
                            f"{moments[0]:.4g} kg·m²")
        elif moments[2] > moments[0] + moments[1] + slack:
            problems.append(f"{name}: principal moments {moments[0]:.4g}, {moments[1]:.4g}, {moments[2]:.4g} kg·m² "
                            "break the triangle inequality")
    for k, what in enumerate(("armature", "viscous friction", "Coulomb friction")):
        values = phi[10 * n + k * n:10 * n + (k + 1) * n]
        for name, value in zip(joint_names, values, strict=True):
            if value < -tolerance:
                problems.append(f"{name}: {what} {value:.4g} is negative")
    return problems


def pseudo_inertia(pi: np.ndarray) -> np.ndarray:
    """The 4×4 pseudo-inertia [[½·tr(I)·1 − I, m·c], [(m·c)ᵀ, m]] of one body's ten parameters (I about
    the frame's origin): positive definite exactly when some mass density has these parameters."""
    m, h = pi[0], pi[1:4]
    ixx, ixy, iyy, ixz, iyz, izz = pi[4:10]
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    J = np.empty((4, 4))
    J[:3, :3] = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    J[:3, 3] = J[3, :3] = h
    J[3, 3] = m
    return J


@dataclass(frozen=True)
class Consistent:
    phi: np.ndarray
    projected: bool  # False: the nearest-prior completion was consistent as it was
    shift: float  # RMS over the base parameters of the move from the estimate, in standard deviations


def from_pseudo_inertia(J: np.ndarray) -> np.ndarray:
    """The ten parameters of a pseudo-inertia (the inverse of pseudo_inertia): I = tr(Σ)·1 − Σ."""
    S = J[:3, :3]
    inertia = np.trace(S) * np.eye(3) - S
    return np.array([J[3, 3], *J[:3, 3], inertia[0, 0], inertia[0, 1], inertia[1, 1], inertia[0, 2], inertia[1, 2],
                     inertia[2, 2]])


_TRIL = np.tril_indices(4)


def consistent_parameters(base: BaseParameters, estimate: Estimate, prior: np.ndarray, n: int) -> Consistent:
    """A physically consistent φ closest to the data: the completion nearest the prior (full_parameters)
    if it is consistent; otherwise min ‖U·(K·φ − β̂)‖² + λ·Σ((φ − φ0)/s)² with UᵀU = Cov(β̂)⁻¹, over φ whose
    bodies are written as pseudo-inertias J_i = L_i·L_iᵀ (L_i lower triangular: ten numbers, as many as a
    body's parameters, and J_i ⪰ 0 by construction) and armature and friction bounded below by 0, by
    bounded nonlinear least squares from the prior (a consistent start). `shift` says how far (RMS, in
    standard deviations) that moved the base parameters from the estimate."""
    start = full_parameters(base, estimate.beta, prior)
    names = tuple(str(i) for i in range(n))
    if not consistency_problems(start, names):
        return Consistent(start, False, 0.0)
    floor = 1e-3 * max(float(np.abs(prior).max()), 1e-12)
    scale = np.abs(prior) + floor
    U = np.linalg.cholesky(estimate.information).T
    weight = 1e-3  # a parameter moved by its own size from the prior costs 1e-6 of one standard deviation²

    def phi_of(x):
        bodies = []
        for i in range(n):
            L = np.zeros((4, 4))
            L[_TRIL] = x[10 * i:10 * i + 10]
            bodies.append(from_pseudo_inertia(L @ L.T))
        return np.concatenate([*bodies, x[10 * n:]])

    def residual(x):
        phi = phi_of(x)
        return np.concatenate([U @ (base.K @ phi - estimate.beta), weight * (phi - prior) / scale])

    UK, P = U @ base.K, len(prior)

    def jacobian(x):
        # φ of a body is linear in J = L·Lᵀ, and ∂J/∂L_ab = E_ab·Lᵀ + L·E_ba
        D = np.zeros((P, P))
        for i in range(n):
            L = np.zeros((4, 4))
            L[_TRIL] = x[10 * i:10 * i + 10]
            for k, (row, col) in enumerate(zip(*_TRIL, strict=True)):
                dJ = np.zeros((4, 4))
                dJ[row, :] += L[:, col]
                dJ[:, row] += L[:, col]
                D[10 * i:10 * i + 10, 10 * i + k] = from_pseudo_inertia(dJ)
        D[10 * n:, 10 * n:] = np.eye(P - 10 * n)
        return np.vstack([UK @ D, weight * D / scale[:, None]])

    x0 = np.concatenate([*(np.linalg.cholesky(pseudo_inertia(prior[10 * i:10 * i + 10]))[_TRIL] for i in range(n)),
                         np.maximum(prior[10 * n:], 0.0)])
    lower = np.concatenate([np.full(10 * n, -np.inf), np.zeros(len(prior) - 10 * n)])
    found = scipy.optimize.least_squares(residual, x0, jac=jacobian, bounds=(lower, np.inf), method="trf",
                                         x_scale="jac", max_nfev=200)
    phi = phi_of(found.x)
    d = base.K @ phi - estimate.beta
    return Consistent(phi, True, float(np.sqrt(max(d @ estimate.information @ d, 0.0) / base.count)))


def apply_parameters(model: pin.Model, phi: np.ndarray) -> tuple[pin.Model, np.ndarray, np.ndarray]:
    """(a copy of the model with φ's inertias and armature, viscous, Coulomb)."""
    n = model.nv
    out = pin.Model(model)
    for i in range(n):
        out.inertias[i + 1] = pin.Inertia.FromDynamicParameters(phi[10 * i:10 * i + 10])
    out.armature = phi[10 * n:11 * n].copy()
    return out, phi[11 * n:12 * n].copy(), phi[12 * n:13 * n].copy()


def zero_phase_lowpass(x: np.ndarray, cutoff_hz: float, rate_hz: float, order: int = 4) -> np.ndarray:
    """A Butterworth low-pass run forward and backward (no delay), along axis 0."""
    sos = scipy.signal.butter(order, cutoff_hz, fs=rate_hz, output="sos")
    return scipy.signal.sosfiltfilt(sos, x, axis=0)


def derivatives(q: np.ndarray, rate_hz: float, cutoff_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, q̇, q̈) from sampled positions: zero-phase low-pass, then central differences."""
    qf = zero_phase_lowpass(q, cutoff_hz, rate_hz)
    dt = 1.0 / rate_hz
    v = np.gradient(qf, dt, axis=0)
    return qf, v, np.gradient(v, dt, axis=0)



def uniform(t: np.ndarray, *columns: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """(t, columns…) on the grid t0, t0 + dt, …: unchanged when already on it."""
    grid = t[0] + dt * np.arange(int(round((t[-1] - t[0]) / dt)) + 1)
    if len(grid) == len(t) and np.allclose(grid, t, atol=1e-3 * dt):
        return (t, *columns)
    return (grid, *(np.column_stack([np.interp(grid, t, c[:, j]) for j in range(c.shape[1])]) for c in columns))


@dataclass(frozen=True)
class Samples:
    """Filtered, aligned and decimated data of one run: q, q̇, q̈ and the torque they happened under."""

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    tau: np.ndarray
    t: np.ndarray
    v_full: np.ndarray  # q̇ at every cycle, for the Coulomb columns
    keep: slice
    rate_hz: float
    filter_hz: float

    def coulomb(self, coulomb_velocity: float) -> np.ndarray:
        """σ(q̇) at every cycle through the same low-pass as τ, at the kept samples. σ is sharp where q̇
        changes sign, and the filtered τ is not: the Coulomb columns must be filtered alike."""
        sign = smooth_sign(self.v_full, coulomb_velocity)
        return zero_phase_lowpass(sign, self.filter_hz, self.rate_hz)[self.keep]


def prepare(t: np.ndarray, q_meas: np.ndarray, tau: np.ndarray, rate_hz: float, filter_hz: float,
            lag: int) -> Samples:
    """From a run's logged cycles. q̇, q̈: the measured positions through a zero-phase 4th-order
    Butterworth low-pass at filter_hz, then central differences. τ: the applied torque held over the
    period before and after each sample averaged (a zero-order hold), `lag` cycles earlier (a bus reply
    carries the state from before the command it answers: lag 1), then the same low-pass, so that
    both sides of τ = Y·φ are filtered alike. The ends, where the filter has no data, are dropped, and
    what is left is kept at ten samples per filter period. Cycles a real-time run skipped (missed
    periods: gaps in t) are filled by linear interpolation first, as the filter needs a uniform grid."""
    t, q_meas, tau = uniform(t, q_meas, tau, dt=1.0 / rate_hz)
    q, v, a = derivatives(q_meas, rate_hz, filter_hz)
    held = np.vstack([tau[:1], tau[:-1]])  # τ over the period before sample k
    aligned = 0.5 * (held + tau)
    if lag:
        aligned = np.vstack([np.repeat(aligned[:1], lag, axis=0), aligned[:-lag]])
    tau_f = zero_phase_lowpass(aligned, filter_hz, rate_hz)
    edge = int(np.ceil(2.0 * rate_hz / filter_hz))
    step = max(1, int(rate_hz / (10.0 * filter_hz)))
    keep = slice(edge, len(t) - edge, step)
    if len(t[keep]) < 2:
        raise ValueError(f"{len(t)} cycles are too few for a {filter_hz:g} Hz filter")
    return Samples(q[keep], v[keep], a[keep], tau_f[keep], t[keep], v, keep, rate_hz, filter_hz)
