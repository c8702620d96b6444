"""Every compiled kernel gives the numbers of the plain NumPy form it replaced.

The plain forms below (named plain_*) are the textbook arithmetic, written as the code was before the
per-cycle math was compiled (git show b5c1c81~1). Where nothing can round differently (clipping,
comparisons, maxima, the noise stream, the fault messages) the comparison is exact; elsewhere each test
states its tolerance and the difference actually observed: rounding, from another summation order
(matrix products, Cholesky against LU) or another library's sin, exp, tanh and pow. A kernel bug moves
a number by far more than rounding, so every tolerance is orders of magnitude below any real slip.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from hilctl import controllers as ctl
from hilctl import observers as obs
from hilctl.disturbance import Disturbance, paper
from hilctl.errors import SafetyFault
from hilctl.model import build_robot, load_urdf, urdf_path
from hilctl.plants.sim import SimPlant
from hilctl.safety import Shaper, Supervisor
from hilctl.stats import RunStats
from hilctl.trajectory import Sine

# The sim profile's arm: UR5 with rotor armature, the true arm 20 % heavier than the nominal model.
ARMATURE = np.array([0.4, 0.4, 0.2, 0.05, 0.05, 0.05])
VISCOUS = np.array([0.8, 0.8, 0.5, 0.1, 0.1, 0.1])
COULOMB = np.array([1.5, 1.5, 1.0, 0.3, 0.3, 0.3])
DT, SIGMA, N = 1e-3, 1e-4, 6


@pytest.fixture(scope="module")
def robot():
    return build_robot(load_urdf(urdf_path("ur5")), urdf_path("ur5"), ARMATURE, mass_scale=1.2, inertia_scale=1.2)


@pytest.fixture(scope="module")
def arm_signals(robot):
    """y_k and τ_k over 400 steps: a slow sine on every joint (0.5 rad, 1 rad/s, phases apart) measured
    with 0.1 mrad noise, and the true arm's inverse dynamics of that sine plus 0.5 N·m of torque noise,
    so the nominal model misses ~20 % of the torque and â has something to estimate."""
    rng = np.random.default_rng(11)
    arg = DT * np.arange(401)[:, None] + 0.5 * np.arange(N)
    q, qd, qdd = 0.5 * np.sin(arg), 0.5 * np.cos(arg), -0.5 * np.sin(arg)
    data = robot.true.createData()
    tau = np.array([pin.rnea(robot.true, data, *row) for row in zip(q, qd, qdd, strict=True)])
    return q + rng.normal(0.0, SIGMA, q.shape), tau + rng.normal(0.0, 0.5, q.shape)


def assert_close_to_range(got, ref, rel, what):
    """|got − ref| ≤ rel × (the largest |ref| of that component over the run), for histories (steps, …)."""
    scale = np.max(np.abs(ref), axis=0)
    worst = np.max(np.abs(got - ref) / np.where(scale > 0, scale, 1.0))
    assert worst <= rel, f"{what}: max relative difference {worst:.3g} > {rel:g}"


# ---------------------------------------------------------------------------------------------------
# 1. EKF-ESO on the nonlinear arm (test_math.py checks it against a linear textbook KF)
# ---------------------------------------------------------------------------------------------------


def measured_steps(skips: bool, steps: int = 400) -> list[tuple[int, int]]:
    """(k, periods): the steps whose measurement the observer takes, and how many periods since the last
    one. With skips, runs of one to three periods go unmeasured (a real-time loop that skipped them)."""
    if not skips:
        return [(k, 1) for k in range(1, steps + 1)]
    out, last = [], 0
    for k in range(1, steps + 1):
        if k % 11 in (3, 7, 8) or k % 29 in (5, 6, 7):
            continue
        out.append((k, k - last))
        last = k
    assert max(m for _, m in out) >= 3
    return out


def plain_ekf_predict(dyn, x, P, tau_prev, Q, dt):
    """Textbook EKF prediction alone (a period without a measurement): x⁻ = f(x), P⁻ = F P Fᵀ + Q."""
    n = x.size // 3
    q, v, a = np.split(x, 3)
    acc, j_q, j_v = dyn.accel_derivatives(q, v, tau_prev)
    h = 0.5 * dt * dt
    eye, zero = np.eye(n), np.zeros((n, n))
    x = np.concatenate([q + dt * v + h * (acc + a), v + dt * (acc + a), a])
    F = np.block([[eye + h * j_q, dt * eye + h * j_v, h * eye],
                  [dt * j_q, eye + dt * j_v, dt * eye],
                  [zero, zero, eye]])
    return x, F @ P @ F.T + Q


def plain_ekf_step(dyn, x, P, y, tau_prev, Q, R, dt):
    """Textbook EKF: x⁻ = f(x), P⁻ = F P Fᵀ + Q, K = P⁻Hᵀ(H P⁻Hᵀ + R)⁻¹, Joseph-form covariance."""
    n = y.size
    x, P = plain_ekf_predict(dyn, x, P, tau_prev, Q, dt)
    eye, zero = np.eye(n), np.zeros((n, n))
    H = np.hstack([eye, zero, zero])
    K = np.linalg.solve(H @ P @ H.T + R, H @ P).T  # S symmetric: (S⁻¹ H P⁻)ᵀ = P⁻Hᵀ S⁻¹
    x = x + K @ (y - H @ x)
    IKH = np.eye(3 * n) - K @ H
    return x, IKH @ P @ IKH.T + K @ R @ K.T


@pytest.mark.parametrize("omega0, skips", [(20.0, False), (100.0, False), (100.0, True)])
def test_ekf_eso_equals_the_plain_numpy_ekf_on_the_ur5(robot, arm_signals, omega0, skips):
    """EkfEso (ekf_step: Fᵀ-ordered products, Cholesky gain, structured Joseph form) against the plain
    EKF above on the UR5 nominal model, 400 steps of a noisy sine: q̂, q̂̇, â and every P entry agree to
    1e-9 of that quantity's largest magnitude over the run. With skips, a measurement that comes m periods
    after the last is the textbook's m − 1 predictions alone, then a step.

    The forms sum in different orders (BLAS and LU against loops and Cholesky), so they differ by
    rounding only: observed ≤ 1e-12 on the states (â, whose gain is largest) and ≤ 3e-12 on P. A wrong
    F block moves P by O(dt), a dropped K·R·Kᵀ term by O(1).
    """
    y, tau = arm_signals
    initial_std = (1e-3, 1e-2, 1.0)
    ekf = obs.EkfEso(obs.NominalDynamics(robot.nominal), DT, omega0, SIGMA, initial_std)
    ekf.reset(y[0])
    dyn = obs.NominalDynamics(robot.nominal)  # its own Data: nothing shared with the filter under test
    Q = np.kron(obs.jerk_noise_q(obs.jerk_density(omega0, SIGMA, DT), DT), np.eye(N))
    R = SIGMA**2 * np.eye(N)
    x = np.concatenate([y[0], np.zeros(2 * N)])
    P = np.diag(np.repeat(np.square(initial_std), N))

    got_x, ref_x, got_P, ref_P = [], [], [], []
    for k, m in measured_steps(skips, len(y) - 1):
        ekf.update(y[k], tau[k - m], m)
        for _ in range(m - 1):
            x, P = plain_ekf_predict(dyn, x, P, tau[k - m], Q, DT)
        x, P = plain_ekf_step(dyn, x, P, y[k], tau[k - m], Q, R, DT)
        got_x.append(np.concatenate([ekf.q, ekf.qd, ekf.a]))
        ref_x.append(x)
        got_P.append(ekf.P.copy())
        ref_P.append(P)
    got_x, ref_x = np.array(got_x), np.array(ref_x)
    for block, name in enumerate(("q̂", "q̂̇", "â")):
        part = slice(block * N, (block + 1) * N)
        assert_close_to_range(got_x[:, part], ref_x[:, part], 1e-9, name)
    assert_close_to_range(np.array(got_P), np.array(ref_P), 1e-9, "P")
    assert np.max(np.abs(ref_x[-1, 2 * N:])) > 1.0  # â really estimates something (the 20 % mass error)


# ---------------------------------------------------------------------------------------------------
# 2. KF-ESO and Han's ESO
# ---------------------------------------------------------------------------------------------------


def plain_kf_eso_step(dyn, q, qd, a, y, tau_prev, dt, gain):
    """Predict with the nominal model plus â, correct with the constant gain (g1, g2, g3)."""
    qdd = dyn.accel(q, qd, tau_prev) + a
    q = q + dt * qd + 0.5 * dt * dt * qdd
    qd = qd + dt * qdd
    innovation = y - q
    return q + gain[0] * innovation, qd + gain[1] * innovation, a + gain[2] * innovation


def plain_han_eso_step(dyn, q, qd, a, y, tau_prev, dt, beta, alpha1, alpha2, delta):
    """Predict with the nominal model plus â, correct through fal of the error; returns the error too."""
    b1, b2, b3 = beta
    qdd = dyn.accel(q, qd, tau_prev) + a
    q = q + dt * qd + 0.5 * dt * dt * qdd
    qd = qd + dt * qdd
    err = q - y
    return q - dt * b1 * err, qd - dt * b2 * obs.fal(err, alpha1, delta), a - dt * b3 * obs.fal(err, alpha2, delta), err


def plain_coast(dyn, q, qd, a, tau_prev, dt):
    """The ESOs' prediction alone, for a period without a measurement: â held."""
    qdd = dyn.accel(q, qd, tau_prev) + a
    return q + dt * qd + 0.5 * dt * dt * qdd, qd + dt * qdd, a


def run_pair(observer, plain_step, y, tau, skips=False):
    """Histories (steps, 3, n) of the observer and of plain_step(q, qd, a, y_k, τ_{k−1}) → (q, qd, a, *extra),
    both from reset(y0), and the extras. With skips (measured_steps), the plain form coasts over the
    periods without a measurement (plain_coast on observer.dyn's model)."""
    observer.reset(y[0])
    state = (y[0].copy(), np.zeros(N), np.zeros(N))
    got, ref, extra = [], [], []
    dyn = obs.NominalDynamics(observer.dyn.model) if skips else None  # its own Data, as the plain forms'
    for k, m in measured_steps(skips, len(y) - 1):
        observer.update(y[k], tau[k - m], m)
        for _ in range(m - 1):
            state = plain_coast(dyn, *state, tau[k - m], DT)
        out = plain_step(*state, y[k], tau[k - m])
        state = out[:3]
        got.append(observer.state.copy())
        ref.append(state)
        extra.append(out[3:])
    return np.array(got), np.array(ref), extra


@pytest.mark.parametrize("skips", [False, True])
def test_kf_eso_equals_the_plain_update(robot, arm_signals, skips):
    """KfEso (kf_eso_step) against the plain constant-gain update on the UR5 nominal model, 400 steps:
    q̂, q̂̇, â to 1e-12 of each one's range over the run (with skips: coasting over the periods without a
    measurement, the gain unchanged).

    Same operations in the same order, and the same Pinocchio call: observed identical; the tolerance
    only allows a compiler to round differently.
    """
    y, tau = arm_signals
    omega0 = 100.0
    kf = obs.KfEso(obs.NominalDynamics(robot.nominal), DT, omega0, SIGMA)
    gain = obs.steady_state_gain(DT, obs.jerk_noise_q(obs.jerk_density(omega0, SIGMA, DT), DT), SIGMA**2)
    dyn = obs.NominalDynamics(robot.nominal)
    got, ref, _ = run_pair(kf, lambda q, qd, a, yk, tk: plain_kf_eso_step(dyn, q, qd, a, yk, tk, DT, gain), y, tau,
                           skips)
    for row, name in enumerate(("q̂", "q̂̇", "â")):
        assert_close_to_range(got[:, row], ref[:, row], 1e-12, name)


@pytest.mark.parametrize("delta, skips", [(1e-3, False), (1e-4, False), (1e-3, True)])
def test_han_eso_equals_the_plain_update_with_fal(robot, arm_signals, delta, skips):
    """HanESO (han_eso_step with its own scalar fal) against the plain update with observers.fal on the
    UR5 nominal model, 400 steps, the sim profile's gains (ω0 = 8, α = 0.5, 0.25): q̂, q̂̇, â to 1e-12
    of each one's range. δ is below the profile's 0.01 (which this sequence's errors, ≤ 2 mrad, never
    reach) so that errors fall on both sides of δ (checked) and both branches of fal are compared.

    The kernel folds the prediction and correction of q̂̇ into one update and has its own pow: rounding
    only, which â's high gain (β3 = 512, through fal's steep |x|^0.25) lifts to ≤ 2e-13 observed.
    """
    y, tau = arm_signals
    omega0, alpha1, alpha2 = 8.0, 0.5, 0.25
    han = obs.HanESO(obs.NominalDynamics(robot.nominal), DT, omega0, alpha1, alpha2, delta)
    beta = (3.0 * omega0, 3.0 * omega0**2, omega0**3)
    dyn = obs.NominalDynamics(robot.nominal)

    def plain(q, qd, a, yk, tk):
        return plain_han_eso_step(dyn, q, qd, a, yk, tk, DT, beta, alpha1, alpha2, delta)

    got, ref, errors = run_pair(han, plain, y, tau, skips)
    errors = np.abs(np.array(errors))
    assert np.any(errors <= delta) and np.any(errors > delta)
    for row, name in enumerate(("q̂", "q̂̇", "â")):
        assert_close_to_range(got[:, row], ref[:, row], 1e-12, name)


# ---------------------------------------------------------------------------------------------------
# 3. The NFTSMC law
# ---------------------------------------------------------------------------------------------------

SURFACES = [
    ctl.Surface(p1=0.5, r1=1.8, p2=0.05, r2=1.4, p3=0.1),  # the sim profile's
    ctl.Surface(p1=1.3, r1=1.6, p2=0.7, r2=1.2, p3=0.4),
]
REACHING = [
    ctl.ClassicReaching(epsilon=1.0, k=10.0),
    ctl.ImprovedReaching(epsilon=1.0, k=10.0, gain_rate=5.0, eta=0.5, boundary=0.02),
]


def plain_nftsmc(controller, q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat):
    """τ = RNEA0(q̂, q̂̇, q̈_d + ψ⁻¹∘(φ∘ė + R(s)) − â), with the law's own Surface and reaching objects."""
    sf = controller.surface
    e, ed = q_d - q_hat, qd_d - qd_hat
    s = sf.s(e, ed)
    qdd_cmd = qdd_d + (sf.phi(e) * ed + controller.reaching(s)) / sf.psi(ed) - a_hat
    return controller.torque(q_hat, qd_hat, qdd_cmd), e, s


def signed_log_uniform(rng, lo, hi, zeros):
    """Magnitudes 10^U(lo, hi) with random signs, and `zeros` of them exactly zero."""
    x = 10.0 ** rng.uniform(lo, hi, N) * rng.choice([-1.0, 1.0], N)
    x[rng.choice(N, zeros, replace=False)] = 0.0
    return x


@pytest.mark.parametrize("reaching", REACHING, ids=["classic", "improved"])
@pytest.mark.parametrize("surface", SURFACES, ids=["profile", "other"])
def test_nftsmc_command_equals_the_law_of_the_dataclasses(robot, surface, reaching):
    """Nftsmc.compute (nftsmc_command, then RNEA) against plain_nftsmc on 300 random states: |e| from
    1e-9 to 10 rad, |ė| from 1e-9 to 100 rad/s, mixed signs, some exactly zero (sig(0) = 0, φ = 1,
    ψ = p3, R(0) = 0), so s falls inside and far outside the boundary layer. e exactly; s and q̈_cmd
    (through τ) to rel 1e-12 of each vector's largest entry.

    The two forms do the same operations; pow, exp and tanh come from different libraries, a few ulps
    at most: observed ≤ 3e-16 on s and ≤ 1e-15 on τ.
    """
    controller = ctl.Nftsmc(robot.nominal, "test", surface, reaching)
    rng = np.random.default_rng(21)
    inside_layer = both_zero = 0
    for case in range(300):
        q_hat, qd_hat = rng.uniform(-np.pi, np.pi, N), rng.uniform(-3.0, 3.0, N)
        q_d = q_hat + signed_log_uniform(rng, -9, 1, zeros=case % 3)
        qd_d = qd_hat + signed_log_uniform(rng, -9, 2, zeros=(case // 3) % 3)
        qdd_d, a_hat = rng.uniform(-5.0, 5.0, N), rng.uniform(-50.0, 50.0, N)
        args = (q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat)
        tau, e, s = controller.compute(*args)
        tau_ref, e_ref, s_ref = plain_nftsmc(controller, *args)
        np.testing.assert_array_equal(e, e_ref)
        np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-12 * np.max(np.abs(s_ref)), err_msg=f"case {case}")
        np.testing.assert_allclose(tau, tau_ref, rtol=0, atol=1e-12 * np.max(np.abs(tau_ref)), err_msg=f"case {case}")
        inside_layer += np.count_nonzero(np.abs(s_ref) < 0.02)
        both_zero += np.count_nonzero((e_ref == 0) & (qd_d == qd_hat))
    assert inside_layer > 50 and both_zero > 0


# ---------------------------------------------------------------------------------------------------
# 4. Command shaping
# ---------------------------------------------------------------------------------------------------

TAU_MAX = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])
Q_MIN, Q_MAX = np.full(N, -2.0), np.array([2.0, 2.0, 3.0, 2.0, 2.0, 1.0])
V_MAX = np.array([3.0, 3.0, 3.0, 6.0, 6.0, 6.0])


def plain_shape(tau_raw, q, qd, prev, max_step):
    """Clip to ±τ_max; at or past a limit only push-back passes; rate limit; push-back again. Updates prev."""
    if not np.all(np.isfinite(tau_raw)):
        bad = [int(i) + 1 for i in np.flatnonzero(~np.isfinite(tau_raw))]
        raise SafetyFault(f"non-finite controller torque on joint(s) {bad}")
    push_down = (q >= Q_MAX) | (qd > V_MAX)
    push_up = (q <= Q_MIN) | (qd < -V_MAX)

    def push_back(tau):
        tau = np.where(push_down, np.minimum(tau, 0.0), tau)
        return np.where(push_up, np.maximum(tau, 0.0), tau)

    tau = push_back(np.clip(tau_raw, -TAU_MAX, TAU_MAX))
    if max_step is not None:
        tau = push_back(np.clip(tau, prev - max_step, prev + max_step))
    prev[:] = tau
    return tau


def shaper_inputs(rng):
    """Per joint, q at/past/inside either limit (or NaN), q̇ at/over/inside ±v_max, τ beyond/at/inside ±τ_max."""
    q = np.choose(rng.integers(0, 7, N), [Q_MIN - 0.1, Q_MIN, Q_MAX, Q_MAX + 0.1, np.full(N, np.nan),
                                          rng.uniform(Q_MIN, Q_MAX), rng.uniform(Q_MIN, Q_MAX)])
    qd = np.choose(rng.integers(0, 6, N), [-V_MAX - 0.5, -V_MAX, V_MAX, V_MAX + 0.5,
                                           rng.uniform(-V_MAX, V_MAX), rng.uniform(-V_MAX, V_MAX)])
    tau = np.choose(rng.integers(0, 5, N), [-TAU_MAX, TAU_MAX, np.zeros(N), rng.uniform(-2.0, 2.0, N) * TAU_MAX,
                                            rng.uniform(-0.2, 0.2, N) * TAU_MAX])
    return tau, q, qd


@pytest.mark.parametrize("rate_limit", [None, 2e4, 1e3], ids=["no-rate-limit", "20Nm-per-cycle", "1Nm-per-cycle"])
def test_shape_torque_equals_the_plain_shaping_over_a_sequence(rate_limit):
    """Shaper.shape (shape_torque) against plain_shape over 2000 cycles of random inputs, prev carried
    from cycle to cycle: every output and prev identical (clip, min/max and ± add no rounding), and
    earlier outputs untouched by later calls. The inputs reach every branch, which is checked: clipped,
    pushed back at a limit, rate-limited, and (with a rate limit) pushed back again after it.
    """
    max_step = None if rate_limit is None else rate_limit * DT
    shaper = Shaper(TAU_MAX, Q_MIN, Q_MAX, V_MAX, DT, rate_limit)
    prev = np.zeros(N)
    rng = np.random.default_rng(31)
    got, ref = [], []
    hits = dict.fromkeys(("clipped", "pushed back", "rate-limited", "pushed back after the rate limit"), False)
    for _ in range(2000):
        tau_raw, q, qd = shaper_inputs(rng)
        before = prev.copy()
        got.append(shaper.shape(tau_raw, q, qd))
        ref.append(plain_shape(tau_raw, q, qd, prev, max_step))
        np.testing.assert_array_equal(shaper.prev, prev)
        down, up = (q >= Q_MAX) | (qd > V_MAX), (q <= Q_MIN) | (qd < -V_MAX)
        hits["clipped"] |= np.any(np.abs(tau_raw) > TAU_MAX)
        hits["pushed back"] |= np.any((down & (tau_raw > 0)) | (up & (tau_raw < 0)))
        if max_step is not None:
            hits["rate-limited"] |= np.any(np.isclose(np.abs(ref[-1] - before), max_step, rtol=1e-12, atol=0))
            hits["pushed back after the rate limit"] |= np.any((down & (before - max_step > 0))
                                                               | (up & (before + max_step < 0)))
    np.testing.assert_array_equal(np.array(got), np.array(ref))
    expected = [name for name in hits if max_step is not None or "rate" not in name]
    assert [name for name in expected if not hits[name]] == []


def non_finite_command():
    bad = np.array([30.0, -12.0, 5.0, 1.0, -1.0, 0.5])
    bad[1], bad[4] = np.nan, -np.inf
    return bad


def test_a_non_finite_torque_changes_nothing_and_shaping_goes_on_from_the_old_prev():
    """After a good command, a command with NaN (joint 2) and −inf (joint 5) raises SafetyFault, in both
    forms, and leaves prev as it was: the next finite command is shaped from the old prev, identically."""
    shaper = Shaper(TAU_MAX, Q_MIN, Q_MAX, V_MAX, DT, rate_limit=2e4)
    prev = np.zeros(N)
    at_rest = np.zeros(N), np.zeros(N)
    command = np.array([30.0, -12.0, 5.0, 1.0, -1.0, 0.5])
    np.testing.assert_array_equal(shaper.shape(command, *at_rest), plain_shape(command, *at_rest, prev, 20.0))
    kept = shaper.prev.copy()
    with pytest.raises(SafetyFault):
        shaper.shape(non_finite_command(), *at_rest)
    with pytest.raises(SafetyFault):
        plain_shape(non_finite_command(), *at_rest, prev, 20.0)
    np.testing.assert_array_equal(shaper.prev, kept)
    np.testing.assert_array_equal(shaper.shape(-command, *at_rest), plain_shape(-command, *at_rest, prev, 20.0))


def test_a_non_finite_torque_fault_names_the_joints():
    """The fault names the joints 1-based as plain numbers, "[2, 5]", as the plain form does."""
    shaper = Shaper(TAU_MAX, Q_MIN, Q_MAX, V_MAX, DT, rate_limit=2e4)
    with pytest.raises(SafetyFault) as plain_fault:
        plain_shape(non_finite_command(), np.zeros(N), np.zeros(N), np.zeros(N), 20.0)
    with pytest.raises(SafetyFault) as fault:
        shaper.shape(non_finite_command(), np.zeros(N), np.zeros(N))
    assert str(plain_fault.value) == "non-finite controller torque on joint(s) [2, 5]"
    assert str(fault.value) == str(plain_fault.value)


# ---------------------------------------------------------------------------------------------------
# 5. Supervision
# ---------------------------------------------------------------------------------------------------


def plain_check(q, qd, e, q_lo, q_hi, v_hi, max_error):
    """Non-finite q, q̇, e first (NaN compares false with every limit), then position, velocity, tracking."""
    for name, x in (("position", q), ("velocity", qd), ("tracking error", e)):
        if not np.all(np.isfinite(x)):
            j = int(np.flatnonzero(~np.isfinite(x))[0])
            raise SafetyFault(f"joint {j + 1} {name} is not finite ({x[j]})")
    if np.any((q < q_lo) | (q > q_hi)):
        j = int(np.flatnonzero((q < q_lo) | (q > q_hi))[0])
        raise SafetyFault(f"joint {j + 1} position {q[j]:.4f} rad outside its limits")
    if np.any(np.abs(qd) > v_hi):
        j = int(np.flatnonzero(np.abs(qd) > v_hi)[0])
        raise SafetyFault(f"joint {j + 1} velocity {qd[j]:.3f} rad/s over its limit")
    if max_error is not None and np.any(np.abs(e) > max_error):
        j = int(np.argmax(np.abs(e)))
        raise SafetyFault(f"joint {j + 1} tracking error {e[j]:.4f} rad over {max_error} rad")


def outcome(check, *args):
    try:
        check(*args)
    except SafetyFault as exc:
        return str(exc)
    return None


FAULT_KINDS = ("position is not finite", "velocity is not finite", "tracking error is not finite",
               "outside its limits", "over its limit", "tracking error")


def fault_kind(message):
    return "no fault" if message is None else next(kind for kind in FAULT_KINDS if kind in message)


def supervisor_case(rng, q_lo, q_hi, v_hi):
    """A state inside every limit, then at random: a joint exactly at, just past or within the margin of
    a limit, over the velocity limit, far off the reference, and NaN/±inf in q, q̇ or e."""
    q, qd, e = rng.uniform(-0.9, 0.9, N), rng.uniform(-0.9, 0.9, N), rng.uniform(-0.05, 0.05, N)
    j = rng.integers(0, N, 6)
    if rng.random() < 0.3:
        q[j[0]] = rng.choice([q_lo[j[0]], q_hi[j[0]]]) + rng.choice([0.0, -1e-3, 1e-3, 0.1])
    if rng.random() < 0.3:
        qd[j[1]] = rng.choice([-1.0, 1.0]) * (v_hi[j[1]] + rng.choice([0.0, -1e-3, 1e-3]))
    if rng.random() < 0.3:
        e[j[2]] = rng.choice([-1.0, 1.0]) * rng.choice([0.1, 0.1 + 1e-9, 0.5, 1e300])
    for x, jx in ((q, j[3]), (qd, j[4]), (e, j[5])):
        if rng.random() < 0.1:
            x[jx] = rng.choice([np.nan, np.inf, -np.inf])
    return q, qd, e


@pytest.mark.parametrize("max_error", [None, 0.1])
def test_first_violation_gives_the_plain_checks_outcome(max_error):
    """Supervisor.check (first_violation, then the words) against plain_check on 3000 random states, with
    some limits infinite: the same outcome, no fault or the identical SafetyFault message. Every kind of
    outcome occurs (checked)."""
    rng = np.random.default_rng(41)
    q_min, q_max, v_max = np.full(N, -2.0), np.full(N, 2.0), np.full(N, 3.0)
    q_min[1], q_max[2], v_max[3] = -np.inf, np.inf, np.inf
    sup = Supervisor(q_min, q_max, v_max, position_margin=0.05, velocity_margin=0.5, max_tracking_error=max_error)
    limits = (q_min - 0.05, q_max + 0.05, v_max + 0.5)
    seen = set()
    for case in range(3000):
        q, qd, e = supervisor_case(rng, *limits)
        expected = outcome(plain_check, q, qd, e, *limits, max_error)
        assert outcome(sup.check, q, qd, e) == expected, f"case {case}: q={q}, qd={qd}, e={e}"
        seen.add(fault_kind(expected))
    kinds = {"no fault", *FAULT_KINDS} - ({"tracking error"} if max_error is None else set())
    assert seen == kinds


# ---------------------------------------------------------------------------------------------------
# 6. The simulated arm
# ---------------------------------------------------------------------------------------------------


def make_sim(robot, substeps, noise_std, quantization, seed):
    return SimPlant(robot, dt=DT, substeps=substeps, disturbance=Disturbance("paper", N), viscous=VISCOUS,
                    coulomb=COULOMB, coulomb_velocity=0.05, noise_std=noise_std, quantization=quantization,
                    rng=np.random.default_rng(seed), q0=np.linspace(-0.3, 0.3, N), v0=np.linspace(0.2, -0.1, N))


def plain_rk4(accel, t, q, v, tau, h):
    """One classic RK4 step of q̇ = v, v̇ = accel(t, q, v, τ) under a held τ."""
    a1 = accel(t, q, v, tau)
    v2 = v + 0.5 * h * a1
    a2 = accel(t + 0.5 * h, q + 0.5 * h * v, v2, tau)
    v3 = v + 0.5 * h * a2
    a3 = accel(t + 0.5 * h, q + 0.5 * h * v2, v3, tau)
    v4 = v + h * a3
    a4 = accel(t + h, q + h * v3, v4, tau)
    return q + h / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)


def plain_measure(q, rng, noise_std, quantization):
    """q plus fresh noise drawn on every call, rounded to the encoder's count grid."""
    y = q + rng.normal(0.0, noise_std, q.shape) if noise_std > 0 else q.copy()
    return np.round(y / quantization) * quantization if quantization > 0 else y


@pytest.mark.parametrize("substeps", [1, 3])
@pytest.mark.parametrize(("noise_std", "quantization"), [(0.0, 0.0), (SIGMA, 0.0), (SIGMA, 2 * np.pi / 2**14)],
                         ids=["exact", "noise", "noise+counts"])
def test_sim_plant_equals_plain_rk4_and_per_call_noise(robot, substeps, noise_std, quantization):
    """SimPlant.exchange (rk4_stage, rk4_finish, noise drawn NOISE_BLOCK samples at a time) against
    plain_rk4 with plant.accel and plain_measure with an identically seeded generator, over 1100 cycles
    (past the first noise block) of a gravity-compensated PD on the measurement: q, q̇ and measurements,
    and every truth() row against (q, q̇, RNEA0(q, q̇, accel) − τ), to 1e-12 of each one's range.

    The kernels do the plain form's operations in its order; only sin, exp and tanh come from another
    library (LLVM's against NumPy's), a few ulps, which the dynamics carry on: observed ≤ 7e-15, often
    bit-identical (the noise stream itself is compared exactly below).
    """
    plant = make_sim(robot, substeps, noise_std, quantization, seed=3)
    accel = make_sim(robot, substeps, noise_std, quantization, seed=3).accel  # its own Data and disturbance
    rng = np.random.default_rng(3)
    nominal, data = robot.nominal, robot.nominal.createData()
    t, q, v, h = 0.0, np.linspace(-0.3, 0.3, N), np.linspace(0.2, -0.1, N), DT / substeps

    y = plant.start()
    y_ref = plain_measure(q, rng, noise_std, quantization)
    got, ref = [], []
    for k in range(1100):
        q_d = 0.4 * np.sin(k * DT + np.arange(N))
        tau = pin.computeGeneralizedGravity(nominal, data, q_d) + 200.0 * (q_d - y_ref)
        y = plant.exchange(tau)
        for _ in range(substeps):
            q, v = plain_rk4(accel, t, q, v, tau, h)
            t += h
        y_ref = plain_measure(q, rng, noise_std, quantization)
        d_ref = pin.rnea(nominal, data, q, v, accel(t, q, v, tau)) - tau
        got.append(np.vstack([y, plant.q, plant.v, plant.truth()]))
        ref.append(np.vstack([y_ref, q, v, q, v, d_ref]))
    got, ref = np.array(got), np.array(ref)
    for rows, name in (([0], "y"), ([1, 3], "q"), ([2, 4], "q̇"), ([5], "d")):
        assert_close_to_range(got[:, rows], ref[:, rows], 1e-12, name)
    assert plant.t == pytest.approx(t, rel=1e-15) and np.max(np.abs(v)) > 0.1  # the arm really moved


@pytest.mark.parametrize("quantization", [0.0, 2 * np.pi / 2**14], ids=["raw", "counts"])
def test_block_drawn_noise_is_the_per_call_stream(robot, quantization):
    """2100 measurements of a plant at rest (two NOISE_BLOCK refills) against plain_measure drawing
    n samples per call from an identically seeded generator: identical, bit for bit."""
    plant = make_sim(robot, 1, SIGMA, quantization, seed=9)
    rng = np.random.default_rng(9)
    q = plant.q.copy()
    got = np.array([plant.measure() for _ in range(2100)])
    np.testing.assert_array_equal(got, np.array([plain_measure(q, rng, SIGMA, quantization) for _ in range(2100)]))
    block = SimPlant.NOISE_BLOCK
    assert not np.array_equal(got[:block], got[block:2 * block])  # a refill draws new noise, not the old block


# ---------------------------------------------------------------------------------------------------
# 7. Reference and disturbance
# ---------------------------------------------------------------------------------------------------


def plain_sine(t, amplitude, omega, phase, offset):
    """q_d = offset + A·sin(ωt + φ) and its two time derivatives."""
    arg = omega * t + phase
    return offset + amplitude * np.sin(arg), amplitude * omega * np.cos(arg), -amplitude * omega**2 * np.sin(arg)


def test_sample_sine_equals_the_formula():
    """Sine.sample (sample_sine) against plain_sine for random amplitudes, frequencies, phases, offsets and
    60 times from −10 s to 1000 s: each row to 1e-14 of its largest possible magnitude (|offset| + |A|,
    |Aω|, |Aω²|), which allows an ulp or two from LLVM's sin and cos against NumPy's; observed identical."""
    rng = np.random.default_rng(51)
    amplitude, omega = rng.uniform(-2.0, 2.0, N), rng.uniform(0.1, 10.0, N)
    phase, offset = rng.uniform(-np.pi, np.pi, N), rng.uniform(-1.0, 1.0, N)
    sine = Sine(amplitude, omega, phase, offset)
    scale = np.array([np.abs(offset) + np.abs(amplitude), np.abs(amplitude * omega), np.abs(amplitude) * omega**2])
    for t in np.concatenate([[0.0, DT], rng.uniform(-10.0, 1000.0, 58)]):
        ref = np.array(plain_sine(t, amplitude, omega, phase, offset))
        assert np.all(np.abs(sine.sample(t) - ref) <= 1e-14 * scale), f"t = {t}"


TIMES = [0.0, 1e-3, 0.1, 0.25, 1.0, 7.3, 123.456]


@pytest.mark.parametrize("scale", [1.0, 0.3, 2.5])
def test_disturbance_equals_the_paper_function_the_constants_and_zero(scale):
    """Disturbance(kind)(t), one expression A·sin(ωt) + B·e^(−λt) + C for every kind, against what each
    kind means: scale·paper(t) for 'paper', scale·values for 'constant' (zeros without values), zeros
    for 'none'. Identical: the same NumPy operations, plus exact zeros."""
    values = np.array([2.0, -1.5, 0.25, 0.0, 3.0, -0.125])
    kinds = {
        "paper": (Disturbance("paper", N, scale), lambda t: scale * paper(t)),
        "constant": (Disturbance("constant", N, scale, values), lambda t: scale * values),
        "constant without values": (Disturbance("constant", N, scale), lambda t: np.zeros(N)),
        "none": (Disturbance("none", N, scale), lambda t: np.zeros(N)),
    }
    for name, (disturbance, plain) in kinds.items():
        for t in TIMES:
            np.testing.assert_array_equal(disturbance(t), plain(t), err_msg=f"{name} at t = {t}")


# ---------------------------------------------------------------------------------------------------
# 8. Run statistics
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("transient_s", [0.0, 0.25, 0.4, 10.0], ids=["from-start", "split", "late", "never-after"])
def test_accumulate_equals_numpy_sums_and_maxima(transient_s):
    """RunStats.add (accumulate) over 500 cycles of random e and τ (both signs, occasional spikes) against
    NumPy sums and maxima of the whole sequence, split at the transient (t ≥ transient_s counts as after,
    and 0.25 s and 0.4 s are sample times): counts and maxima identical, sums and the summary's RMS and
    mean (NaN if nothing is after) to rel 1e-12, which allows for np.sum's pairwise order (≤ 500 eps);
    observed identical, as np.sum down axis 0 adds row by row in time order, like accumulate."""
    rng = np.random.default_rng(61)
    t = DT * np.arange(500)
    e = rng.normal(0.0, 1e-3, (500, N)) * np.where(rng.random((500, N)) < 0.02, 100.0, 1.0)
    tau = rng.normal(0.0, 20.0, (500, N))
    stats = RunStats(N, transient_s)
    for row in zip(t, e, tau, strict=True):
        stats.add(*row)
    after = t >= transient_s
    assert (stats.count, stats.count_after) == (500, np.count_nonzero(after))
    np.testing.assert_array_equal(stats.max_e, np.max(np.abs(e), axis=0))
    np.testing.assert_array_equal(stats.peak_tau, np.max(np.abs(tau), axis=0))
    np.testing.assert_allclose(stats.sum_e2, np.sum(e**2, axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats.sum_abs_e_after, np.sum(np.abs(e[after]), axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats.sum_tau2, np.sum(tau**2, axis=0), rtol=1e-12)
    summary = stats.summary()
    np.testing.assert_allclose(summary.rms_e, np.sqrt(np.mean(e**2, axis=0)), rtol=1e-12)
    np.testing.assert_allclose(summary.rms_tau, np.sqrt(np.mean(tau**2, axis=0)), rtol=1e-12)
    mean_after = np.mean(np.abs(e[after]), axis=0) if after.any() else np.full(N, np.nan)
    np.testing.assert_allclose(summary.mean_e_after, mean_after, rtol=1e-12)
