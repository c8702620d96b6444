"""hilctl identify: the regressor, base parameters and estimate by identities and known answers; the
excitation's limits and rest; the nominal-model file; the command end to end."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import yaml
from cli_calls import check_contract, invoke, one_error_line

from hilctl import excitation as ex
from hilctl import identification as idf
from hilctl.model import JointFriction, load_urdf, scaled_copy, urdf_path
from hilctl.nominal import dump_nominal, load_nominal, nominal_document
from hilctl.observers import NominalDynamics

VC = 0.02


@pytest.fixture(autouse=True)
def one_blas_thread():
    """As hilctl identify does: BLAS threads over small matrices on a shared machine only fight."""
    from hilctl.identify import one_blas_thread

    with one_blas_thread():
        yield


@pytest.fixture(scope="module")
def arm():
    model = load_urdf(urdf_path("ur5"))
    model.armature = np.array([0.4, 0.4, 0.2, 0.05, 0.05, 0.05])
    names = tuple(model.names[1:])
    return model, names, idf.base_parameters(model, names, VC, np.random.default_rng(3), 60)


def friction_torque(v, viscous, coulomb):
    return viscous * v + coulomb * np.tanh(v / VC)


VISCOUS = np.array([0.8, 0.8, 0.5, 0.1, 0.1, 0.1])
COULOMB = np.array([1.5, 1.5, 1.0, 0.3, 0.3, 0.3])


def test_regressor_times_parameters_is_inverse_dynamics_with_friction(arm):
    model, _, _ = arm
    true = scaled_copy(model, 1.2, 1.2)
    phi = idf.standard_parameters(true, VISCOUS, COULOMB)
    q, v, a = idf.random_states(model, np.random.default_rng(0), 20)
    Y = idf.stacked_regressor(model, q, v, a, VC)
    data = true.createData()
    for k in range(len(q)):
        tau = pin.rnea(true, data, q[k], v[k], a[k]) + friction_torque(v[k], VISCOUS, COULOMB)
        np.testing.assert_allclose(Y[k] @ phi, tau, atol=1e-9)


def test_base_parameters_reproduce_the_torque_on_new_states(arm):
    model, _, base = arm
    assert 0 < base.count < 13 * model.nv
    phi = idf.standard_parameters(scaled_copy(model, 1.3, 0.9), VISCOUS, COULOMB)
    q, v, a = idf.random_states(model, np.random.default_rng(11), 20)  # not the states QR saw
    Y = idf.stacked_regressor(model, q, v, a, VC)
    np.testing.assert_allclose(base.reduce(Y) @ base.of(phi), Y @ phi, atol=1e-9)
    # and the base regressor has full column rank: each base parameter changes some torque
    assert np.linalg.matrix_rank(base.reduce(Y).reshape(-1, base.count)) == base.count


def test_least_squares_recovers_the_base_parameters_from_noise_free_torques(arm):
    model, names, base = arm
    phi = idf.standard_parameters(scaled_copy(model, 1.2, 1.2), VISCOUS, COULOMB)
    q, v, a = idf.random_states(model, np.random.default_rng(5), 200)
    Yb = base.reduce(idf.stacked_regressor(model, q, v, a, VC))
    est = idf.weighted_least_squares(Yb, Yb @ base.of(phi))
    np.testing.assert_allclose(est.beta, base.of(phi), rtol=1e-7, atol=1e-9)
    assert np.all(est.residual_rms < 1e-8)
    # a parameter set with those base parameters: the nearest the prior, and it gives the same torques
    prior = idf.standard_parameters(model, np.zeros(6), np.zeros(6))
    full = idf.full_parameters(base, est.beta, prior)
    np.testing.assert_allclose(base.of(full), base.of(phi), rtol=1e-7, atol=1e-9)


def test_noisy_torques_give_standard_deviations_that_cover_the_error(arm):
    model, _, base = arm
    phi = idf.standard_parameters(scaled_copy(model, 1.2, 1.2), VISCOUS, COULOMB)
    q, v, a = idf.random_states(model, np.random.default_rng(6), 300)
    Yb = base.reduce(idf.stacked_regressor(model, q, v, a, VC))
    rng = np.random.default_rng(7)
    sigma = np.array([0.5, 0.5, 0.3, 0.05, 0.05, 0.05])
    est = idf.weighted_least_squares(Yb, Yb @ base.of(phi) + rng.normal(0, 1, (300, 6)) * sigma)
    np.testing.assert_allclose(est.joint_sigma, sigma, rtol=0.15)
    z = (est.beta - base.of(phi)) / est.std
    assert np.sqrt(np.mean(z**2)) < 2.0  # the errors are of the size the standard deviations say


def test_consistency_checks_name_what_no_body_can_have():
    names = ("a",)
    good = np.concatenate([pin.Inertia(2.0, np.array([0.1, 0, 0]), np.diag([0.02, 0.03, 0.04]))
                           .toDynamicParameters(), [0.1, 0.2, 0.3]])
    assert idf.consistency_problems(good, names) == []
    negative_mass = good.copy()
    negative_mass[0] = -1.0
    assert "mass -1 kg is not positive" in idf.consistency_problems(negative_mass, names)[0]
    rod = pin.Inertia(1.0, np.zeros(3), np.diag([0.01, 0.01, 0.05])).toDynamicParameters()  # 0.05 > 0.01 + 0.01
    assert "triangle inequality" in idf.consistency_problems(np.concatenate([rod, [0, 0, 0]]), names)[0]
    negative_friction = good.copy()
    negative_friction[11] = -0.2
    assert "viscous friction -0.2 is negative" in idf.consistency_problems(negative_friction, names)[0]
    np.testing.assert_allclose(idf.from_pseudo_inertia(idf.pseudo_inertia(good[:10])), good[:10], atol=1e-15)
    assert np.linalg.eigvalsh(idf.pseudo_inertia(rod))[0] < 0 < np.linalg.eigvalsh(idf.pseudo_inertia(good[:10]))[0]


def test_an_inconsistent_estimate_is_projected_onto_a_consistent_arm(arm):
    model, names, base = arm
    truth = idf.standard_parameters(scaled_copy(model, 1.2, 1.2), VISCOUS, COULOMB)
    q, v, a = idf.random_states(model, np.random.default_rng(8), 200)
    Yb = base.reduce(idf.stacked_regressor(model, q, v, a, VC))
    est = idf.weighted_least_squares(Yb, Yb @ base.of(truth) + np.random.default_rng(9).normal(0, 0.05, (200, 6)))
    prior = idf.standard_parameters(model, np.zeros(6), np.zeros(6))
    assert idf.consistency_problems(idf.full_parameters(base, est.beta, prior), names)  # the case in point
    fit = idf.consistent_parameters(base, est, prior, 6)
    assert fit.projected and idf.consistency_problems(fit.phi, names) == []
    truth_shift = base.of(truth) - est.beta
    assert fit.shift <= np.sqrt(truth_shift @ est.information @ truth_shift / base.count) + 1e-6  # the truth is one


def test_zero_phase_derivatives_of_a_sine():
    rate, t = 1000.0, np.arange(0, 4, 1e-3)
    q = np.sin(2 * np.pi * 0.5 * t)[:, None]
    qf, v, a = idf.derivatives(q, rate, 10.0)
    inner = slice(800, -800)  # the filter's edges, where it has no data, are dropped by prepare()
    w = 2 * np.pi * 0.5
    np.testing.assert_allclose(v[inner, 0], w * np.cos(w * t[inner]), atol=2e-4 * w)
    np.testing.assert_allclose(a[inner, 0], -w * w * np.sin(w * t[inner]), atol=2e-3 * w * w)


def test_the_excitation_starts_and_ends_at_rest_inside_its_bounds(arm):
    model, _, base = arm
    q0 = np.array([0.0, -1.0, 0.5, 0.0, 0.3, 0.0])
    limits = (np.full(6, -2 * np.pi), np.full(6, 2 * np.pi), np.full(6, 3.15), np.array([150, 150, 150, 28, 28, 28.0]))
    bounds = ex.limit_bounds(q0, *limits, amplitude=0.6, speed=0.5, torque_margin=0.5)
    design = ex.design_excitation(model, base, q0, bounds, 4.0, 3, VC, np.random.default_rng(2), 3, 2)
    traj = design.trajectory
    assert np.isfinite(design.condition) and design.evaluated >= 1
    assert ex.within(traj, model, bounds) == []
    for t in (0.0, traj.period, 2 * traj.period):
        np.testing.assert_allclose(traj.sample(t), np.vstack([q0, np.zeros(6), np.zeros(6)]), atol=1e-12)
    # q̇ and q̈ are the derivatives of q
    h, t = 1e-5, 1.234
    np.testing.assert_allclose((traj.sample(t + h)[0] - traj.sample(t - h)[0]) / (2 * h), traj.sample(t)[1], atol=1e-6)
    np.testing.assert_allclose((traj.sample(t + h)[1] - traj.sample(t - h)[1]) / (2 * h), traj.sample(t)[2], atol=1e-5)
    assert np.ptp(traj.displacement(ex.sample_times(traj, 500))[0], axis=0).min() > 0.05  # every joint moves


def test_nominal_dynamics_with_friction_and_its_derivatives(arm):
    model, _, _ = arm
    friction = JointFriction(VISCOUS, COULOMB, 0.05)
    dyn = NominalDynamics(model, friction)
    q, v, tau = np.full(6, 0.3), np.array([0.1, -0.2, 0.05, 0.3, -0.01, 0.0]), np.linspace(-5, 5, 6)
    expected = pin.aba(model, model.createData(), q, v, tau - friction.torque(v))
    np.testing.assert_allclose(dyn.accel(q, v, tau), expected, atol=1e-12)
    _, _, dv = dyn.accel_derivatives(q, v, tau)
    h = 1e-6
    numeric = np.column_stack([(dyn.accel(q, v + h * e, tau) - dyn.accel(q, v - h * e, tau)) / (2 * h)
                               for e in np.eye(6)])
    np.testing.assert_allclose(dv, numeric, rtol=1e-5, atol=1e-5)


def test_the_nominal_file_round_trips_and_names_bad_keys(arm, tmp_path):
    model, names, _ = arm
    changed = scaled_copy(model, 1.2, 1.1)
    friction = JointFriction(VISCOUS, COULOMB, 0.03)
    path = tmp_path / "nominal.yaml"
    path.write_text(dump_nominal(nominal_document(changed, names, friction, {"note": "test"})))
    loaded, got = load_nominal(path, model, names, "robot.nominal")
    for i in range(1, model.njoints):
        np.testing.assert_allclose(loaded.inertias[i].toDynamicParameters(),
                                   changed.inertias[i].toDynamicParameters(), atol=1e-12)
    np.testing.assert_allclose(loaded.armature, changed.armature)
    np.testing.assert_allclose(got.viscous, VISCOUS)
    assert got.velocity == 0.03
    doc = yaml.safe_load(path.read_text())
    doc["joints"]["elbow_joint"]["mass"] = -2
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(Exception, match=r"nominal.yaml: joints.elbow_joint.mass = -2"):
        load_nominal(path, model, names, "robot.nominal")


def test_identify_writes_a_nominal_file_that_run_accepts(tmp_path):
    short = ["--set", "rate_hz=250", "--set", "identify.period_s=2", "--set", "identify.periods=1",
             "--set", "identify.harmonics=3", "--set", "identify.candidates=2", "--set", "identify.refinements=0",
             "--set", "identify.coulomb_velocity=0.05", "--set", f"log.dir={tmp_path / 'logs'}"]
    out = tmp_path / "identified.yaml"
    call = invoke("identify", "--profile", "sim", "--out", str(out), *short, cwd=tmp_path)
    check_contract(call, "identify")
    assert call.code == 0, call.err
    assert "cond(Y_b)" in call.out and "nominal model:" in call.out and "validation" in call.out
    assert "base parameters with their standard deviations" in call.out
    assert (tmp_path / "identified-validation.png").stat().st_size > 10_000
    doc = yaml.safe_load(out.read_text())
    assert doc["format"] == "hilctl-nominal-1" and len(doc["joints"]) == 6
    assert len(list((tmp_path / "logs").glob("*-identify.mcap"))) == 1
    assert len(list((tmp_path / "logs").glob("*-validate.mcap"))) == 1
    # heavier than the URDF's, as the simulated arm is, and a better predictor of the validation torque
    assert doc["joints"]["shoulder_lift_joint"]["mass"] > 8.393
    info = doc["identification"]
    for joint in ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint"):
        assert info["validation_error_rms"][joint] < 0.5 * info["validation_error_rms_original"][joint], joint
    run = invoke("run", "--profile", "sim", "--set", "robot.nominal=identified.yaml", "--duration", "0.2",
                 "--controller", "ctc-pd", "--set", f"log.dir={tmp_path / 'logs'}", cwd=tmp_path)
    check_contract(run, "run with the identified model")
    assert run.code == 0, run.err
    doc["joints"]["wrist_1_joint"]["inertia"] = [0.01, 0, 0.01, 0, 0, 0.05]  # Izz > Ixx + Iyy
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    bad = invoke("run", "--profile", "sim", "--set", "robot.nominal=bad.yaml", "--duration", "0.2", cwd=tmp_path)
    one_error_line(bad, "bad.yaml", "joints.wrist_1_joint.inertia", "triangle inequality")
    missing = invoke("run", "--profile", "sim", "--set", "robot.nominal=nowhere.yaml", "--duration", "0.2",
                     cwd=tmp_path)
    one_error_line(missing, "--set robot.nominal=nowhere.yaml", "not found")
    nowhere = invoke("identify", "--profile", "sim", "--out", str(tmp_path / "no" / "x.yaml"), cwd=tmp_path)
    one_error_line(nowhere, "--out", "does not exist")


def test_identification_over_the_emulated_can_arm_in_lockstep(tmp_path):
    """The whole CAN path (driver codecs, the emulated arm, replies a cycle behind): the identified model
    predicts the validation torque far better than the URDF's on the joints that carry load."""
    from hilctl import identify as ident
    from hilctl.experiment import Experiment
    from hilctl.log_reader import read_log
    from hilctl.profile import load_profile

    lp = load_profile("canbus", [f"log.dir={tmp_path}", "identify.period_s=2", "identify.periods=1",
                                 "identify.harmonics=3", "identify.candidates=2", "identify.refinements=0",
                                 "identify.speed=0.25", "identify.amplitude=0.5"])
    plan = ident.plan(lp)
    logs = []
    for what, run_lp, traj in (("identify", plan.lp, plan.excitation.trajectory),
                               ("validate", plan.lp_validation, plan.validation.trajectory)):
        exp = Experiment(run_lp, ident.TRACKING, emulate="lockstep", trajectory=ident.StartPose(traj))
        logs.append(read_log(ident.run_logged(exp, what, None).log_path))
    assert logs[0].metadata["emulator"] == "lockstep" and logs[0].metadata["plant"] == "can"
    result = ident.estimate(plan, *logs)
    assert result.problems == []
    assert result.coulomb_velocity == lp.profile.plant.friction.coulomb_velocity  # the emulated arm's, of six
    v = result.validation
    for j in (1, 2):  # shoulder lift and elbow: the gravity-loaded joints
        assert v.rms(v.identified)[j] < 0.25 * v.rms(v.original)[j], j


def test_an_excitation_refuses_an_arm_away_from_its_start_pose(tmp_path):
    """Its limits hold from the pose it was designed for: elsewhere the run stops before any command."""
    from hilctl.experiment import Experiment
    from hilctl.identify import StartPose
    from hilctl.profile import load_profile

    traj = ex.FourierTrajectory(np.pi, np.ones((6, 3)), np.ones((6, 3)), np.zeros(6))
    lp = load_profile("sim", [f"log.dir={tmp_path}", "duration_s=0.1", "plant.q0=[0, 0.2, 0, 0, 0, 0]"])
    result = Experiment(lp, "ctc-pd", trajectory=StartPose(traj)).run()
    assert result.outcome.fault and result.outcome.cycles == 0
    assert "joint 2 stands 0.200 rad from the excitation's start pose" in result.outcome.reason
    lp = load_profile("sim", [f"log.dir={tmp_path}", "duration_s=0.1", "plant.q0=[0, 0.02, 0, 0, 0, 0]"])
    assert not Experiment(lp, "ctc-pd", trajectory=StartPose(traj)).run().outcome.fault  # within 0.05 rad


def test_cycles_a_real_time_run_skipped_are_interpolated_before_filtering():
    dt = 0.01
    t = np.arange(0, 2, dt)
    kept = np.r_[0:50, 53:len(t)]  # three missed periods
    q = np.column_stack([t, 2 * t])
    grid, filled = idf.uniform(t[kept], q[kept], dt=dt)
    np.testing.assert_allclose(grid, t, atol=1e-12)
    np.testing.assert_allclose(filled, q, atol=1e-12)  # linear data: interpolation is exact
    same = idf.uniform(t, q, dt=dt)
    assert same[0] is t and same[1] is q
