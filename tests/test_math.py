"""The control math checked by identities and hand-computed answers (the README's "What is implemented").

Expected values are derived here from the formulas (or from independent textbook implementations),
never copied from running hilctl. Every tolerance says why it is what it is.
"""

import math

import numpy as np
import pinocchio as pin
import pytest

from hilctl import controllers as ctl
from hilctl import observers as obs
from hilctl.disturbance import paper
from hilctl.model import load_urdf, urdf_path
from hilctl.trajectory import BlendFromPose, Sine

# The paper's parameter set, plus a second, unrelated one so no identity holds by coincidence.
SURFACES = [
    ctl.Surface(p1=0.5, r1=1.8, p2=0.05, r2=1.4, p3=0.1),
    ctl.Surface(p1=1.3, r1=1.6, p2=0.7, r2=1.2, p3=0.4),
]
ARMATURE = np.array([0.4, 0.4, 0.2, 0.05, 0.05, 0.05])
DT = 1e-3


def random_away_from_zero(rng, n, lo=0.05, hi=2.0):
    """Random magnitudes in [lo, hi] with random signs (keeps |x|^(r−1) smooth around the samples)."""
    return rng.uniform(lo, hi, n) * rng.choice([-1.0, 1.0], n)


# ---------------------------------------------------------------------------------------------------
# 1. fal
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [0.25, 0.5, 0.75])
@pytest.mark.parametrize("delta", [0.01, 0.1, 2.0])
@pytest.mark.parametrize("side", [1.0, -1.0])
def test_fal_is_continuous_at_delta(alpha, delta, side):
    """fal's linear and power branches meet at |x| = δ: limits from inside and outside agree.

    The two points are 1e-12 (relative) either side of δ and fal's log-slope is ≤ 1 there, so a
    continuous fal differs by ~1e-12; 1e-9 leaves room for pow() rounding, while a wrong exponent in the
    linear branch (e.g. δ^(α−1)) would differ at O(1).
    """
    inside = obs.fal(np.array([side * delta * (1 - 1e-12)]), alpha, delta)[0]
    outside = obs.fal(np.array([side * delta * (1 + 1e-12)]), alpha, delta)[0]
    assert inside == pytest.approx(outside, rel=1e-9)
    assert outside == pytest.approx(side * delta**alpha, rel=1e-9)


@pytest.mark.parametrize(
    ("x", "alpha", "delta", "expected"),
    [
        (0.005, 0.5, 0.01, 0.05),  # inside: 0.005 / 0.01^0.5 = 0.005 / 0.1
        (-0.005, 0.5, 0.01, -0.05),
        (0.04, 0.5, 0.01, 0.2),  # outside: 0.04^0.5
        (-0.09, 0.5, 0.01, -0.3),
        (1 / 32, 0.25, 1 / 16, 0.25),  # inside: (1/32) / (1/16)^0.75 = (1/32) / (1/8)
        (16.0, 0.25, 1 / 16, 2.0),  # outside: 16^0.25
        (-81.0, 0.25, 0.01, -3.0),  # outside: −81^0.25
        (0.0, 0.5, 0.01, 0.0),
    ],
)
def test_fal_hand_computed_values(x, alpha, delta, expected):
    """fal = x/δ^(1−α) inside |x| ≤ δ and |x|^α·sign(x) outside (rel 1e-12: a few ulps of pow)."""
    assert obs.fal(np.array([x]), alpha, delta)[0] == pytest.approx(expected, rel=1e-12, abs=1e-300)


def test_fal_is_odd():
    """fal(−x) = −fal(x) on both branches (the formula is sign-symmetric, so equal to 1 ulp)."""
    x = np.random.default_rng(1).uniform(-0.05, 0.05, 200)  # straddles δ = 0.01 on both sides
    for alpha in (0.25, 0.5):
        np.testing.assert_allclose(obs.fal(-x, alpha, 0.01), -obs.fal(x, alpha, 0.01), rtol=1e-15, atol=0)


# ---------------------------------------------------------------------------------------------------
# 2. sat and sig
# ---------------------------------------------------------------------------------------------------


def test_sat_is_identity_inside_and_unit_outside():
    """sat(x) = x on [−1, 1] exactly, +1 above and −1 below (a clip introduces no rounding)."""
    inside = np.linspace(-1.0, 1.0, 41)
    np.testing.assert_array_equal(ctl.sat(inside), inside)
    above = np.array([1.0 + 1e-12, 1.5, 7.0, 1e9, np.inf])
    np.testing.assert_array_equal(ctl.sat(above), np.ones_like(above))
    np.testing.assert_array_equal(ctl.sat(-above), -np.ones_like(above))


@pytest.mark.parametrize(
    ("x", "r", "expected"),
    [
        (4.0, 0.5, 2.0),
        (-4.0, 1.5, -8.0),
        (0.25, 2.0, 0.0625),
        (-27.0, 1 / 3, -3.0),
        (-0.5, 1.0, -0.5),
        (0.0, 1.4, 0.0),
    ],
)
def test_sig_hand_computed_values(x, r, expected):
    """sig(x, r) = |x|^r·sign(x) (rel 1e-12: pow of non-exact exponents like 1/3 is a few ulps off)."""
    assert ctl.sig(np.array([x]), r)[0] == pytest.approx(expected, rel=1e-12, abs=1e-300)


def test_sig_is_odd():
    """sig(−x, r) = −sig(x, r) (sign-symmetric formula: equal to 1 ulp)."""
    x = np.random.default_rng(2).uniform(-3.0, 3.0, 200)
    for r in (0.3, 1.2, 1.8):
        np.testing.assert_allclose(ctl.sig(-x, r), -ctl.sig(x, r), rtol=1e-15, atol=0)


# ---------------------------------------------------------------------------------------------------
# 3. The sliding surface
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sf", SURFACES)
def test_phi_and_psi_are_the_partial_derivatives_of_s(sf):
    """φ = ∂s/∂e and ψ = ∂s/∂ė elementwise: the full Jacobians by central differences are diag(φ), diag(ψ).

    h = 1e-6 on |x| ∈ [0.05, 2]: truncation h²·|s'''|/6 ≲ 1e-11, rounding eps·|s|/h ≲ 1e-9 against
    φ ≥ 1, ψ ≥ p3 ≥ 0.1, so rel 1e-6 is safe yet far below any real slip (e.g. the paper's extra sign(e),
    which flips φ's correction term for e < 0).
    """
    rng = np.random.default_rng(3)
    n, h = 12, 1e-6
    e, ed = random_away_from_zero(rng, n), random_away_from_zero(rng, n)
    jac_e, jac_ed = np.empty((n, n)), np.empty((n, n))
    for j in range(n):
        step = np.zeros(n)
        step[j] = h
        jac_e[:, j] = (sf.s(e + step, ed) - sf.s(e - step, ed)) / (2 * h)
        jac_ed[:, j] = (sf.s(e, ed + step) - sf.s(e, ed - step)) / (2 * h)
    np.testing.assert_allclose(jac_e, np.diag(sf.phi(e)), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(jac_ed, np.diag(sf.psi(ed)), rtol=1e-6, atol=1e-6 * sf.p3)


@pytest.mark.parametrize("sf", SURFACES)
def test_psi_is_bounded_below_by_p3_and_phi_is_one_at_zero(sf):
    """ψ(ė) ≥ p3 > 0 everywhere (so ψ⁻¹ is bounded), with equality at ė = 0; φ(0) = 1 exactly."""
    ed = np.concatenate([[0.0, -0.0, 1e-300, -1e-300, 1e-12], np.linspace(-50.0, 50.0, 1001)])
    assert np.all(sf.psi(ed) >= sf.p3)
    assert sf.psi(np.zeros(3)) == pytest.approx(np.full(3, sf.p3), rel=0, abs=0)
    assert sf.phi(np.zeros(3)) == pytest.approx(np.ones(3), rel=0, abs=0)


# ---------------------------------------------------------------------------------------------------
# 4. Reaching laws
# ---------------------------------------------------------------------------------------------------


def improved(eta=0.5, boundary=0.02):
    return ctl.ImprovedReaching(epsilon=1.5, k=10.0, gain_rate=5.0, eta=eta, boundary=boundary)


def g_by_hand(s, gain_rate, eta):
    a = np.abs(s)
    return np.exp(np.tanh(gain_rate * a)) / (eta + (1.0 - eta) * np.exp(-a))


@pytest.mark.parametrize("eta", [0.2, 0.5, 0.8])
def test_improved_gain_is_one_on_the_surface_and_e_over_eta_far_away(eta):
    """g(0) = exp(0)/(η + 1 − η) = 1; g(±50) = e/η to rel 1e-6 (tanh(250) = 1 and e^−50 ≈ 2e-22)."""
    law = improved(eta)
    assert law.gain(np.array([0.0]))[0] == pytest.approx(1.0, rel=1e-15)
    assert law.gain(np.array([50.0, -50.0])) == pytest.approx(np.full(2, math.e / eta), rel=1e-6)


@pytest.mark.parametrize("eta", [0.2, 0.5, 0.8])
def test_improved_gain_is_even_and_nondecreasing_in_abs_s(eta):
    """g depends on |s| only and never decreases as |s| grows (numerator ↑, denominator ↓ for η < 1).

    Allowed dip 1e-14·g: neighbouring grid points on the plateau may differ by a rounding of exp/tanh.
    """
    law = improved(eta)
    s = np.linspace(0.0, 30.0, 3001)
    g = law.gain(s)
    assert np.all(np.diff(g) >= -1e-14 * g[1:])
    np.testing.assert_array_equal(law.gain(-s), g)
    assert g[-1] > g[0]  # it really grows, from 1 towards e/η


def test_improved_reaching_is_odd_and_matches_the_formula_inside_and_outside_the_layer():
    """R(s) = k·s + ε·g(s)·s/Φ for |s| ≤ Φ, k·s + ε·g(s)·sign(s) beyond; R(−s) = −R(s). rel 1e-12: same
    arithmetic in another order."""
    law = improved(eta=0.5, boundary=0.02)
    rng = np.random.default_rng(4)
    inside = rng.uniform(-0.02, 0.02, 100)
    outside = random_away_from_zero(rng, 100, lo=0.021, hi=40.0)
    g_in, g_out = g_by_hand(inside, 5.0, 0.5), g_by_hand(outside, 5.0, 0.5)
    np.testing.assert_allclose(law(inside), 10.0 * inside + 1.5 * g_in * inside / 0.02, rtol=1e-12)
    np.testing.assert_allclose(law(outside), 10.0 * outside + 1.5 * g_out * np.sign(outside), rtol=1e-12)
    s = np.concatenate([inside, outside])
    np.testing.assert_allclose(law(-s), -law(s), rtol=1e-15, atol=0)
    assert law(np.array([0.0]))[0] == 0.0


def test_classic_reaching_is_eps_sign_plus_k_s():
    """R(s) = ε·sign(s) + k·s, with R(0) = 0 (rel 1e-15: one multiply-add)."""
    law = ctl.ClassicReaching(epsilon=1.5, k=10.0)
    s = np.array([-3.0, -0.01, 0.0, 1e-9, 0.5, 20.0])
    expected = np.array([-1.5 - 30.0, -1.5 - 0.1, 0.0, 1.5 + 1e-8, 1.5 + 5.0, 1.5 + 200.0])
    np.testing.assert_allclose(law(s), expected, rtol=1e-15, atol=0)


# ---------------------------------------------------------------------------------------------------
# 5. RNEA form of the control law = M0(q̂)(…) + n0(q̂, q̂̇)
# ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ur5_nominal():
    model = load_urdf(urdf_path("ur5"))
    model.armature = ARMATURE.copy()
    return model


def mass_matrix(model, q):
    """M0(q) from CRBA (upper triangle filled) symmetrised."""
    M = pin.crba(model, model.createData(), q).copy()
    return np.triu(M) + np.triu(M, 1).T


def random_state(rng):
    q_hat = rng.uniform(-math.pi, math.pi, 6)
    qd_hat = rng.uniform(-2.0, 2.0, 6)
    q_d = q_hat + rng.uniform(-0.3, 0.3, 6)
    qd_d = qd_hat + rng.uniform(-0.5, 0.5, 6)
    qdd_d = rng.uniform(-3.0, 3.0, 6)
    a_hat = rng.uniform(-5.0, 5.0, 6)
    return q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat


def test_the_check_below_includes_the_armature(ur5_nominal):
    """CRBA adds the armature to M0's diagonal, so the M0-form reference really contains it (1e-12 abs)."""
    q = np.random.default_rng(5).uniform(-math.pi, math.pi, 6)
    bare = pin.Model(ur5_nominal)
    bare.armature = np.zeros(6)
    np.testing.assert_allclose(np.diag(mass_matrix(ur5_nominal, q)) - np.diag(mass_matrix(bare, q)), ARMATURE,
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("reaching", [improved(), ctl.ClassicReaching(epsilon=1.0, k=10.0)],
                         ids=["improved", "classic"])
@pytest.mark.parametrize("seed", range(5))
def test_nftsmc_rnea_equals_mass_matrix_form(ur5_nominal, reaching, seed):
    """Nftsmc's τ = M0(q̂)[q̈_d + ψ⁻¹∘(φ∘ė + R(s)) − â] + n0(q̂, q̂̇), with e, ė, s, φ, ψ written out here.

    rel 1e-9 of max|τ|: RNEA and CRBA+NLE are both exact recursions, they differ by rounding (~1e-14).
    """
    rng = np.random.default_rng(100 + seed)
    q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat = random_state(rng)
    sf = SURFACES[0]
    controller = ctl.Nftsmc(ur5_nominal, "test", sf, reaching)
    tau, e, s = controller.compute(q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat)

    e_ref, ed_ref = q_d - q_hat, qd_d - qd_hat
    s_ref = (e_ref + sf.p1 * np.abs(e_ref) ** sf.r1 * np.sign(e_ref)
             + sf.p2 * np.abs(ed_ref) ** sf.r2 * np.sign(ed_ref) + sf.p3 * ed_ref)
    phi = 1.0 + sf.p1 * sf.r1 * np.abs(e_ref) ** (sf.r1 - 1.0)
    psi = sf.p2 * sf.r2 * np.abs(ed_ref) ** (sf.r2 - 1.0) + sf.p3
    qdd_cmd = qdd_d + (phi * ed_ref + reaching(s_ref)) / psi - a_hat
    data = ur5_nominal.createData()
    tau_ref = mass_matrix(ur5_nominal, q_hat) @ qdd_cmd + pin.nonLinearEffects(ur5_nominal, data, q_hat, qd_hat)

    np.testing.assert_allclose(e, e_ref, rtol=1e-15, atol=0)
    np.testing.assert_allclose(s, s_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(tau, tau_ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(tau_ref)))


@pytest.mark.parametrize("seed", range(5))
def test_computed_torque_pd_rnea_equals_mass_matrix_form(ur5_nominal, seed):
    """ComputedTorquePD's τ = M0(q̂)[q̈_d + Kp·e + Kd·ė − â] + n0(q̂, q̂̇), s ≡ 0 (rel 1e-9: rounding only)."""
    rng = np.random.default_rng(200 + seed)
    q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat = random_state(rng)
    kp, kd = rng.uniform(50.0, 400.0, 6), rng.uniform(5.0, 40.0, 6)
    tau, e, s = ctl.ComputedTorquePD(ur5_nominal, kp, kd).compute(q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat)

    e_ref = q_d - q_hat
    qdd_cmd = qdd_d + kp * e_ref + kd * (qd_d - qd_hat) - a_hat
    data = ur5_nominal.createData()
    tau_ref = mass_matrix(ur5_nominal, q_hat) @ qdd_cmd + pin.nonLinearEffects(ur5_nominal, data, q_hat, qd_hat)

    np.testing.assert_allclose(e, e_ref, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(s, np.zeros(6))
    np.testing.assert_allclose(tau, tau_ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(tau_ref)))


# ---------------------------------------------------------------------------------------------------
# 6. ESO convergence on a known plant
# ---------------------------------------------------------------------------------------------------


class DoubleIntegrator:
    """Nominal dynamics q̈ = τ per joint (M0 = I, n0 = 0); Jacobians are zero."""

    def __init__(self, n):
        self.n = n

    def accel(self, q, v, tau):
        return np.array(tau, dtype=float)

    def accel_derivatives(self, q, v, tau):
        return np.array(tau, dtype=float), np.zeros((self.n, self.n)), np.zeros((self.n, self.n))


# ω0 = 20 for all three: the slowest error mode then decays at ≥ 10 rad/s (Kalman: Butterworth radius
# 20, real part 10; Han's ESO linearised inside δ: s³ + 60s² + 12000s + 253000, slowest real part ≈ 18.7),
# so after 3 s the initial error has shrunk by ≤ e^−30 and only rounding is left.
OBSERVERS = {
    "eso": lambda dyn: obs.HanESO(dyn, DT, omega0=20.0, alpha1=0.5, alpha2=0.25, delta=0.01),
    "ekf-eso": lambda dyn: obs.EkfEso(dyn, DT, omega0=20.0, measurement_std=1e-4),
    "kf-eso": lambda dyn: obs.KfEso(dyn, DT, omega0=20.0, measurement_std=1e-4),
}


def run_on_double_integrator(observer, q0, v0, a_true, seconds):
    """Exact measurements of q(t) = q0 + v0·t + ½a·t² with τ ≡ 0; returns the last true (q, q̇)."""
    observer.reset(q0.copy())
    zero = np.zeros_like(q0)
    for k in range(1, int(round(seconds / DT)) + 1):
        t = k * DT
        q, v = q0 + v0 * t + 0.5 * a_true * t * t, v0 + a_true * t
        observer.update(q, zero)
    return q, v


@pytest.mark.parametrize("kind", OBSERVERS)
def test_observer_converges_to_a_constant_disturbance(kind):
    """With exact measurements of a double integrator pushed by an unknown constant a*, â → a*, q̂ → q, q̂̇ → q̇.

    Tolerances (rounding floor ≈ 1e-13 rad, ≈ 1e-11 rad/s² because â is q rounding ×1/dt²): q 1e-9 rad,
    q̂̇ 1e-7 rad/s, â 1e-6 rad/s².
    """
    a_true = np.array([2.0, -1.0, 0.5])
    q0, v0 = np.array([0.1, -0.2, 0.3]), np.zeros(3)
    observer = OBSERVERS[kind](DoubleIntegrator(3))
    q, v = run_on_double_integrator(observer, q0, v0, a_true, seconds=3.0)
    assert np.all(np.abs(observer.q - q) < 1e-9)
    assert np.all(np.abs(observer.qd - v) < 1e-7)
    assert np.all(np.abs(observer.a - a_true) < 1e-6)


def test_han_eso_velocity_estimate_is_of_step_k_under_acceleration():
    """Under constant acceleration, q̂̇ at step k should be q̇(t_k) (1e-7 rad/s, as for the Kalman ESOs),
    not q̇(t_k + dt/2); the discrepancy 0.5·dt·a* = 1e-3 rad/s is 10⁴ × the tolerance."""
    a_true = np.array([2.0, -1.0, 0.5])
    observer = OBSERVERS["eso"](DoubleIntegrator(3))
    _, v = run_on_double_integrator(observer, np.zeros(3), np.zeros(3), a_true, seconds=3.0)
    assert np.all(np.abs(observer.qd - v) < 1e-7)


@pytest.mark.parametrize("kind", OBSERVERS)
def test_estimate_at_step_k_is_of_step_k_not_k_plus_1(kind):
    """At constant velocity v and no disturbance, steady |q̂ − q| ≪ |v|·dt (a one-step-ahead estimate would
    be off by exactly v·dt; we require 1000× less), and q̂̇ → v, â → 0."""
    v0 = np.array([0.5, -0.3, 1.0])
    observer = OBSERVERS[kind](DoubleIntegrator(3))
    q, v = run_on_double_integrator(observer, np.array([0.1, -0.2, 0.3]), v0, np.zeros(3), seconds=3.0)
    assert np.all(np.abs(observer.q - q) < 1e-3 * np.abs(v0) * DT)
    assert np.all(np.abs(observer.qd - v) < 1e-7)
    assert np.all(np.abs(observer.a) < 1e-6)


# ---------------------------------------------------------------------------------------------------
# 7. The EKF on a linear system is the textbook Kalman filter
# ---------------------------------------------------------------------------------------------------

A_Q = np.array([[-4.0, 1.0], [0.5, -3.0]])
A_V = np.array([[-0.5, 0.2], [0.1, -0.3]])
B_IN = np.array([[1.0, 0.2], [-0.3, 0.8]])


class LinearDynamics:
    """q̈ = A_q q + A_v v + B τ, coupled between the two joints."""

    n = 2

    def accel(self, q, v, tau):
        return A_Q @ q + A_V @ v + B_IN @ tau

    def accel_derivatives(self, q, v, tau):
        return self.accel(q, v, tau), A_Q.copy(), A_V.copy()


def textbook_linear_kf(omega0: float, sigma: float):
    """F, G, H, Q, R of the textbook Kalman filter over [q, q̇, a] for LinearDynamics at period DT."""
    n = LinearDynamics.n
    eye, zero = np.eye(n), np.zeros((n, n))
    half = 0.5 * DT * DT
    F = np.block([[eye + half * A_Q, DT * eye + half * A_V, half * eye],
                  [DT * A_Q, eye + DT * A_V, DT * eye],
                  [zero, zero, eye]])
    G = np.vstack([half * B_IN, DT * B_IN, zero])
    H = np.hstack([eye, zero, zero])
    Q = np.kron(obs.jerk_noise_q(obs.jerk_density(omega0, sigma, DT), DT), eye)
    return F, G, H, Q, sigma**2 * eye


def test_ekf_eso_equals_textbook_kalman_filter_on_a_linear_system():
    """EkfEso (Joseph form) = standard-form linear KF with the same F, G, Q, R, P0, x0, y and τ sequences.

    States agree to rel 1e-9 of each block's size and covariances to 1e-9 of √(P_ii P_jj), at every one of
    400 steps: the two differ only by rounding (Joseph = standard form for the optimal gain; ~1e-12 seen).
    """
    n, omega0, sigma, initial_std = 2, 20.0, 1e-3, (1e-3, 1e-2, 1.0)
    ekf = obs.EkfEso(LinearDynamics(), DT, omega0, sigma, initial_std)
    F, G, H, Q, R = textbook_linear_kf(omega0, sigma)
    half = 0.5 * DT * DT

    rng = np.random.default_rng(7)
    q_true, v_true, d_true = np.array([0.3, -0.2]), np.array([0.1, 0.4]), np.array([1.5, -0.7])
    y0 = q_true + sigma * rng.standard_normal(n)
    ekf.reset(y0)
    x = np.concatenate([y0, np.zeros(n), np.zeros(n)])
    P = np.diag(np.concatenate([np.full(n, s * s) for s in initial_std]))
    np.testing.assert_array_equal(ekf.P, P)

    tau_prev = np.zeros(n)
    for k in range(400):
        acc = LinearDynamics().accel(q_true, v_true, tau_prev) + d_true  # the plant, with a disturbance
        q_true, v_true = q_true + DT * v_true + half * acc, v_true + DT * acc
        y = q_true + sigma * rng.standard_normal(n)

        ekf.update(y, tau_prev)
        x_prior = F @ x + G @ tau_prev
        P_prior = F @ P @ F.T + Q
        K = P_prior @ H.T @ np.linalg.inv(H @ P_prior @ H.T + R)
        x = x_prior + K @ (y - H @ x_prior)
        P = (np.eye(3 * n) - K @ H) @ P_prior

        for got, ref in zip((ekf.q, ekf.qd, ekf.a), np.split(x, 3), strict=True):
            np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)), err_msg=f"step {k}")
        scale = np.sqrt(np.outer(np.diag(P), np.diag(P)))
        assert np.max(np.abs(ekf.P - P) / scale) < 1e-9, f"step {k}"
        tau_prev = np.array([np.sin(k * DT), -0.5 * np.sin(2 * k * DT)]) + 0.1 * rng.standard_normal(n)


def test_a_measurement_after_skipped_periods_is_the_textbook_filter_with_those_measurements_missing():
    """update(y, τ, periods=m) = the textbook filter's m − 1 predictions alone (x = F x + G τ, P = F P Fᵀ + Q:
    no measurement came), then its step, τ held throughout (the motors keep the last command while a
    real-time loop skips periods). Same tolerances as above, 300 measurements 1 to 4 periods apart."""
    n, omega0, sigma = 2, 20.0, 1e-3
    ekf = obs.EkfEso(LinearDynamics(), DT, omega0, sigma)
    F, G, H, Q, R = textbook_linear_kf(omega0, sigma)
    rng = np.random.default_rng(3)
    y0 = np.array([0.2, -0.1])
    ekf.reset(y0)
    x, P = np.concatenate([y0, np.zeros(2 * n)]), ekf.P.copy()
    for k in range(300):
        m = 1 + k % 4
        tau = np.array([np.sin(0.01 * k), 0.5]) + 0.1 * rng.standard_normal(n)
        y = 0.3 * np.sin(0.02 * k) + np.array([0.2, -0.1]) + sigma * rng.standard_normal(n)
        ekf.update(y, tau, m)
        for _ in range(m):
            x, P = F @ x + G @ tau, F @ P @ F.T + Q
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x, P = x + K @ (y - H @ x), (np.eye(3 * n) - K @ H) @ P
        np.testing.assert_allclose(ekf.x, x, rtol=1e-9, atol=1e-9 * np.max(np.abs(x)), err_msg=f"step {k}")
        scale = np.sqrt(np.outer(np.diag(P), np.diag(P)))
        assert np.max(np.abs(ekf.P - P) / scale) < 1e-9, f"step {k}"


def test_the_finite_difference_velocity_spans_the_skipped_periods():
    """No observer: q̂̇ = (y − q̂)/(m·dt) over a measurement m periods after the last."""
    fd = obs.FiniteDifference(2, DT)
    fd.reset(np.array([0.1, 0.2]))
    fd.update(np.array([0.1 + 3 * DT * 0.5, 0.2 - 3 * DT * 2.0]), np.zeros(2), 3)
    np.testing.assert_allclose(fd.qd, [0.5, -2.0], rtol=1e-12)


# ---------------------------------------------------------------------------------------------------
# 8. KF-ESO's steady-state gain
# ---------------------------------------------------------------------------------------------------

F3 = np.array([[1.0, DT, 0.5 * DT * DT], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
H3 = np.array([[1.0, 0.0, 0.0]])
SIGMA = 1e-4


def steady_gain_and_closed_loop(omega0):
    q3 = obs.jerk_noise_q(obs.jerk_density(omega0, SIGMA, DT), DT)
    gain = obs.steady_state_gain(DT, q3, SIGMA**2)
    closed_loop = (np.eye(3) - np.outer(gain, H3)) @ F3  # e_k = (I − K H) F e_{k−1}
    return q3, gain, closed_loop


@pytest.mark.parametrize("omega0", [20.0, 100.0])
def test_steady_state_gain_is_a_fixed_point_of_the_riccati_recursion(omega0):
    """From the steady posterior covariance of the filter with gain K, one predict/update returns K again.

    That covariance solves P = A P Aᵀ + (I−KH) Q (I−KH)ᵀ + r K Kᵀ with A = (I−KH)F (Joseph form, valid for
    any K; solved here directly, not by iterating). rel 1e-10: the Riccati iteration stops on a 1e-13
    change in K, and K's smallest entry is ≈ 2ω0·dt ≥ 0.04.
    """
    q3, gain, A = steady_gain_and_closed_loop(omega0)
    r = SIGMA**2
    ikh = np.eye(3) - np.outer(gain, H3)
    W = ikh @ q3 @ ikh.T + r * np.outer(gain, gain)
    P = np.linalg.solve(np.eye(9) - np.kron(A, A), W.reshape(-1)).reshape(3, 3)
    P_prior = F3 @ P @ F3.T + q3
    gain_again = P_prior[:, 0] / (P_prior[0, 0] + r)
    np.testing.assert_allclose(gain_again, gain, rtol=1e-10, atol=0)


@pytest.mark.parametrize("omega0", [20.0, 100.0])
def test_steady_state_filter_poles_have_radius_omega0(omega0):
    """The error poles z of (I − KH)F, mapped by log(z)/dt, lie on the Butterworth circle |s| = ω0
    (the parameterisation's promise (q_a/r)^(1/6) = ω0) within 10 %, and are stable."""
    _, _, A = steady_gain_and_closed_loop(omega0)
    z = np.linalg.eigvals(A).astype(complex)
    assert np.all(np.abs(z) < 1.0)
    radius = np.abs(np.log(z) / DT)
    np.testing.assert_allclose(radius, omega0, rtol=0.1)


# ---------------------------------------------------------------------------------------------------
# 9. The paper's disturbance
# ---------------------------------------------------------------------------------------------------


def test_paper_disturbance_known_values():
    """d = [sin t + e^−10t, 0.4 sin πt, sin t + e^−10t, 0.2 sin 2πt, sin t + e^−10t, 0.4 sin 2πt] (paper, sec. 5).

    t = 0: sin 0 + e^0 = 1 on joints 1, 3, 5 and 0 elsewhere. t = 0.25: sin 0.25 + e^−2.5 ≈ 0.329489,
    0.4·sin(π/4) = 0.2√2, 0.2·sin(π/2) = 0.2, 0.4·sin(π/2) = 0.4. rel 1e-12: libm rounding only.
    """
    np.testing.assert_allclose(paper(0.0), [1.0, 0.0, 1.0, 0.0, 1.0, 0.0], rtol=1e-12, atol=1e-15)
    odd = math.sin(0.25) + math.exp(-2.5)
    assert odd == pytest.approx(0.329489, abs=1e-6)  # the hand value, to the digits written above
    np.testing.assert_allclose(paper(0.25), [odd, 0.2 * math.sqrt(2.0), odd, 0.2, odd, 0.4], rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------------------------------------
# 10. Reference trajectory
# ---------------------------------------------------------------------------------------------------


def test_sine_derivatives_match_central_differences():
    """q̇_d and q̈_d are the time derivatives of q_d and q̇_d. h = 1e-5 s: truncation A·ω³·h²/6 ≤ 5e-10
    (A ≤ 1.5, ω ≤ 3), rounding eps·|q|/h ≈ 1e-10, so 1e-7 abs is safe; a wrong factor of ω fails by O(1)."""
    traj = Sine(amplitude=[1.0, 0.5, 1.5], omega=[1.0, 3.0, 0.7], phase=[0.0, 0.4, -1.1], offset=[0.2, 0.0, -0.5])
    h = 1e-5
    for t in (0.0, 0.37, 2.0, 9.5):
        (q_m, qd_m, _), (q_p, qd_p, _) = traj.sample(t - h), traj.sample(t + h)
        _, qd, qdd = traj.sample(t)
        np.testing.assert_allclose((q_p - q_m) / (2 * h), qd, rtol=0, atol=1e-7)
        np.testing.assert_allclose((qd_p - qd_m) / (2 * h), qdd, rtol=0, atol=1e-7)


def test_the_blend_from_the_measured_pose_starts_still_ends_on_the_reference_and_is_smooth():
    """BlendFromPose: at t = 0 the measured pose at rest (s = ṡ = s̈ = 0), from blend_s on the inner
    reference itself, and in between q̇_d, q̈_d the derivatives of q_d, q̇_d (central differences as above:
    the quintic's third derivative is ≤ 60/T³ · |gap| ≈ 10 here, truncation ≤ 2e-9). It also matches the
    NumPy form of the blend exactly (the kernel does the same operations in the same order)."""
    sine = dict(amplitude=[1.0, 0.5, 1.5], omega=[1.0, 3.0, 0.7], phase=[0.0, 0.4, -1.1], offset=[0.2, 0.0, -0.5])
    inner, T, q0 = Sine(**sine), 1.5, np.array([0.9, -0.3, 0.4])
    traj = BlendFromPose(Sine(**sine), T)
    traj.start_from(q0)
    q, qd, qdd = traj.sample(0.0)
    np.testing.assert_array_equal(q, q0)
    assert not qd.any() and not qdd.any()
    for t in (T, T + 0.3):
        np.testing.assert_array_equal(traj.sample(t), inner.sample(t))
    h = 1e-5
    for t in (0.2, 0.75, 1.3):
        (q_m, qd_m, _), (q_p, qd_p, _) = traj.sample(t - h), traj.sample(t + h)
        q, qd, qdd = traj.sample(t)
        np.testing.assert_allclose((q_p - q_m) / (2 * h), qd, rtol=0, atol=1e-7)
        np.testing.assert_allclose((qd_p - qd_m) / (2 * h), qdd, rtol=0, atol=1e-7)
        x = t / T
        s, ds = x**3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2 / T
        dds = 60 * x * (1 - x) * (1 - 2 * x) / T**2
        iq, iqd, iqdd = inner.sample(t)
        gap = iq - q0
        for got, want in zip((q, qd, qdd), (q0 + s * gap, ds * gap + s * iqd, dds * gap + 2 * ds * iqd + s * iqdd),
                             strict=True):
            np.testing.assert_array_equal(got, want)
