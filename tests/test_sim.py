"""The simulated arm and the closed loop: integrator accuracy, reproducibility, tracking."""

import numpy as np
import pinocchio as pin
import pytest

from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.profile import load_profile


def run(tmp_path, controller="e-e-nftsmc", *overrides):
    lp = load_profile("sim", [f"log.dir={tmp_path}", *overrides])
    return Experiment(lp, controller).run()


@pytest.mark.parametrize("controller", ["e-e-nftsmc", "nftsmc"])
def test_halving_the_integration_step_changes_a_1s_closed_loop_run_by_under_a_microradian(tmp_path, controller):
    """RK4 at the control period is converged: two substeps move q_true by < 1 µrad over 1 s of closed loop.

    1 µrad is 1 % of the sensor noise (0.1 mrad), so the step size cannot change any reported figure.
    The measured change is ≈ 6e-8 rad (one substep vs two) and ≈ 3e-9 (two vs four), a 4th-order ratio.
    """
    q = {}
    for substeps in (1, 2):
        result = run(tmp_path, controller, "duration_s=1", f"plant.substeps={substeps}")
        q[substeps] = read_log(result.log_path).fields["q_true"]
    assert q[1].shape == q[2].shape == (1000, 6)
    assert np.max(np.abs(q[1] - q[2])) < 1e-6


def test_the_plant_integrates_the_true_arms_dynamics(tmp_path):
    """With no control input (and no friction) the arm falls as the true model's aba predicts."""
    lp = load_profile("sim", [f"log.dir={tmp_path}", "plant.noise_std=0", "disturbance.kind=none",
                              "plant.friction.viscous=0", "plant.friction.coulomb=0",
                              "plant.q0=[0, -1.0, 0.5, 0, 0, 0]"])
    exp = Experiment(lp, "e-e-nftsmc")
    plant, model = exp.plant, exp.robot.true
    q0 = plant.q.copy()
    y = plant.exchange(np.zeros(6))
    qdd0 = pin.aba(model, model.createData(), q0, np.zeros(6), np.zeros(6))
    dt = exp.dt
    assert np.allclose(y, q0 + 0.5 * qdd0 * dt**2, atol=1e-9)  # O(dt³) remainder ≈ 1e-10 rad
    assert np.allclose(plant.v, qdd0 * dt, rtol=1e-3)


def test_lumped_disturbance_truth_closes_the_nominal_model(tmp_path):
    """d_true is what the nominal model misses: M0(q)·q̈ + n0(q, q̇) = τ + d at the sample instant."""
    lp = load_profile("sim", [f"log.dir={tmp_path}"])
    exp = Experiment(lp, "e-e-nftsmc")
    plant = exp.plant
    tau = np.array([5.0, -20.0, 3.0, 0.5, -0.2, 0.1])
    for _ in range(50):
        plant.exchange(tau)
    q, v, d = plant.truth()
    qdd = plant.accel(plant.t, q, v, tau)
    nominal = exp.robot.nominal
    data = nominal.createData()
    M = pin.crba(nominal, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    assert np.allclose(M @ qdd + pin.nonLinearEffects(nominal, data, q, v), tau + d, atol=1e-9)
    # The arm is 20 % heavier and has friction, so d is not small: it is what the observers must find.
    assert np.max(np.abs(d)) > 0.1


def test_a_run_is_reproducible_from_its_seed(tmp_path):
    a = read_log(run(tmp_path, "e-e-nftsmc", "duration_s=0.2", "seed=5").log_path)
    b = read_log(run(tmp_path, "e-e-nftsmc", "duration_s=0.2", "seed=5").log_path)
    c = read_log(run(tmp_path, "e-e-nftsmc", "duration_s=0.2", "seed=6").log_path)
    assert np.array_equal(a.fields["q_meas"], b.fields["q_meas"])
    assert np.array_equal(a.fields["tau_applied"], b.fields["tau_applied"])
    assert not np.array_equal(a.fields["q_meas"], c.fields["q_meas"])


def test_encoder_quantisation_puts_measurements_on_the_count_grid(tmp_path):
    step = 2 * np.pi / 2**14
    log = read_log(run(tmp_path, "e-e-nftsmc", "duration_s=0.05", f"plant.quantization={step}").log_path)
    counts = log.fields["q_meas"] / step
    assert np.allclose(counts, np.round(counts), atol=1e-6)


def test_ee_nftsmc_tracks_the_sim_profile(tmp_path):
    """The default experiment tracks: mean |q_d − q_true| after 2 s stays below 2.5 mrad on every joint.

    Why 2.5 mrad: what remains after the transient is the EKF-ESO's lag behind the disturbance's
    2π rad/s components, largest on the light wrist joints (measured 0.07–1.7 mrad, joint 6 worst).
    The bound leaves ~45 % margin for platform differences in floating point, and still fails if the
    disturbance compensation breaks: without it (nftsmc, same seed) joints 4–6 sit at 13–77 mrad.
    """
    result = run(tmp_path, "e-e-nftsmc")
    assert result.outcome.cycles == 10_000 and not result.outcome.fault
    log = read_log(result.log_path)
    after = log.t >= 2.0
    mean_abs_e = np.mean(np.abs(log.fields["q_des"][after] - log.fields["q_true"][after]), axis=0)
    assert np.all(mean_abs_e < 2.5e-3), mean_abs_e
    assert np.allclose(mean_abs_e, result.summary.mean_e_after)  # the run summary agrees with the log


def test_the_disturbance_torque_from_rnea_equals_the_mass_matrix_product(tmp_path):
    """d̂ = M0(q̂)·â is logged as the RNEA without gravity at q̇ = 0; it must equal the CRBA mass matrix times â."""
    from hilctl.observers import NominalDynamics

    exp = Experiment(load_profile("sim", [f"log.dir={tmp_path}"]), "e-e-nftsmc")
    model = exp.robot.nominal
    dyn, data = NominalDynamics(model), model.createData()
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, a = rng.uniform(-2, 2, 6), rng.normal(0, 5, 6)
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(dyn.inertia_times(q, a), M @ a, rtol=1e-10, atol=1e-12)


def test_the_ground_truths_evaluation_kept_for_the_next_period_changes_no_value(tmp_path):
    """The truth leaves its evaluation of the instant in the arm's memo, and the next period's first stage
    takes it up (hilctl.plants.sim.stage_inputs). An arm whose truth is read every period must step exactly
    like one whose truth is never read, and each truth must be what a fresh evaluation gives; a state
    changed at the same instant must not take up the evaluation of the state before."""
    from hilctl.plants import sim

    def arm():
        return Experiment(load_profile("sim", [f"log.dir={tmp_path}"]), "e-e-nftsmc").plant

    read, unread = arm(), arm()
    read.start(), unread.start()
    rng = np.random.default_rng(5)
    tc, nc = read._true_chain, read._nominal_chain
    for k in range(300):
        tau = rng.normal(0.0, 10.0, 6)
        truth = read.truth().copy()
        fresh = np.zeros((3, 6))
        sim.sim_truth(tc.links, tc.base_acc, nc.links, nc.base_acc, read.t, read._work.copy(), read._terms,
                      read._constants, fresh, sim.stage_memo(6))
        assert np.array_equal(truth, fresh)
        if k == 150:  # the same instant, another state
            for plant in (read, unread):
                plant.q[:] += 1e-3
                plant.v[:] *= 0.5
        assert np.array_equal(read.exchange(tau), unread.exchange(tau))
        assert np.array_equal(read.x, unread.x) and read.t == unread.t


STRATEGIES = ("nftsmc", "e-nftsmc", "e-e-nftsmc", "ctc-pd")


def _logged(tmp_path, controller, *overrides):
    result = run(tmp_path, controller, "duration_s=2", *overrides)
    assert result.outcome.cycles == 2000 and not result.outcome.fault
    return read_log(result.log_path)


@pytest.mark.parametrize("controller", STRATEGIES)
@pytest.mark.parametrize("overrides", [(), ("robot.urdf=arm6_dm", "robot.armature=0.02", "safety.torque_limit=40")],
                         ids=["ur5", "arm6_dm"])
def test_the_compiled_dynamics_give_the_pinocchio_loops_trajectories(tmp_path, monkeypatch, controller, overrides):
    """Rule 1 of issue 19: the loop with hilctl.rigidbody's compiled dynamics (plant, observer, controller,
    d̂, ground truth) against the same loop with Pinocchio's everywhere, as before (the fallback, forced by
    refusing every model), 2 s of closed loop: every logged field within 1e-9 of the reference's.

    Both compute the same dynamics in a different order of operations (a few ulps a call); the closed
    loop carries that on without growing it: measured over 10 s on both arms and every strategy, q_true
    within 1e-14 rad and every field within 7e-13 of its range (τ, d̂ and d_true the largest), so 1e-9
    has three orders of magnitude of margin and still fails on any real difference in the dynamics."""
    from hilctl import rigidbody

    fast = _logged(tmp_path / "fast", controller, *overrides)

    def refuse(model):
        raise rigidbody.UnsupportedModel("forced: Pinocchio's path")

    monkeypatch.setattr(rigidbody.SerialChain, "of", staticmethod(refuse))
    reference = _logged(tmp_path / "reference", controller, *overrides)
    assert set(fast.fields) == set(reference.fields)
    for name, expected in reference.fields.items():
        scale = max(1.0, float(np.max(np.abs(expected))))
        np.testing.assert_allclose(fast.fields[name], expected, rtol=0, atol=1e-9 * scale, err_msg=name)


def _both_loops(tmp_path, controller, *overrides):
    """The same run with its cycles in compiled stretches (hilctl.sim_cycles) and all in the loop's Python."""
    results = []
    for compiled in (True, False):
        lp = load_profile("sim", [f"log.dir={tmp_path / str(compiled)}", *overrides])
        exp = Experiment(lp, controller, compiled_cycles=compiled)
        assert (exp.stretches is not None) == compiled
        result = exp.run()
        results.append((result, read_log(result.log_path)))
    return results


def _assert_the_same_run(stretched, python):
    (fast, fast_log), (slow, slow_log) = stretched, python
    assert fast.outcome.cycles == slow.outcome.cycles and fast.outcome.reason == slow.outcome.reason
    assert np.array_equal(fast_log.k, slow_log.k) and np.array_equal(fast_log.t, slow_log.t)
    assert fast_log.fields.keys() == slow_log.fields.keys()
    for name, expected in slow_log.fields.items():
        assert np.array_equal(fast_log.fields[name], expected), name
    for name in ("rms_e", "max_e", "mean_e_after", "rms_tau", "peak_tau"):
        assert np.array_equal(getattr(fast.summary, name), getattr(slow.summary, name), equal_nan=True), name
    assert [(e["t"], e["kind"], e["reason"], e["detail"]) for e in fast_log.events] == \
        [(e["t"], e["kind"], e["reason"], e["detail"]) for e in slow_log.events]


@pytest.mark.parametrize("controller", STRATEGIES)
@pytest.mark.parametrize("overrides", [(), ("robot.urdf=arm6_dm", "robot.armature=0.02", "safety.torque_limit=40")],
                         ids=["ur5", "arm6_dm"])
def test_the_compiled_cycles_log_what_the_python_loop_logs_to_the_last_bit(tmp_path, controller, overrides):
    """Rule 1 of issue 19 for hilctl.sim_cycles: the same kernels in the same order on the same values, so
    not close but equal: every logged field, the times, the summary and the events. 1.2 s crosses a block
    of the measurement noise (1024 draws) and the transient is set inside the run."""
    _assert_the_same_run(*_both_loops(tmp_path, controller, "duration_s=1.2", "transient_s=0.5", *overrides))


@pytest.mark.parametrize("overrides", [
    ("observer.kind=kf-eso",),
    ("plant.quantization=1e-4", "plant.substeps=3"),
    ("plant.noise_std=0", "safety.torque_rate_limit=2000", "trajectory.offset=0.3", "trajectory.phase=0.5"),
], ids=["kf-eso", "quantized-substeps", "noiseless-rate-limited"])
def test_the_compiled_cycles_take_every_setting_the_python_loop_takes(tmp_path, overrides):
    _assert_the_same_run(*_both_loops(tmp_path, "e-e-nftsmc", "duration_s=0.6", *overrides))


@pytest.mark.parametrize("controller, overrides, reason", [
    ("e-e-nftsmc", ("safety.max_tracking_error=0.01",), "tracking error"),
    ("nftsmc", ("safety.max_tracking_error=0.01",), "tracking error"),
    ("e-e-nftsmc", ("disturbance.scale=40",), "velocity"),
])
def test_a_cycle_that_faults_inside_a_compiled_stretch_is_told_and_logged_as_the_python_loop_does(
        tmp_path, controller, overrides, reason):
    """The stretch stops before the refused cycle, puts back what it changed, and the loop runs that cycle
    itself: the same fault, on the same cycle, with the same last row logged (no torque applied)."""
    stretched, python = _both_loops(tmp_path, controller, "duration_s=1", *overrides)
    _assert_the_same_run(stretched, python)
    result, log = stretched
    assert result.outcome.fault and reason in result.outcome.reason
    assert 1 < result.outcome.cycles < 1000 and np.all(log.fields["tau_applied"][-1] == 0.0)


def test_only_a_run_whose_every_part_has_a_compiled_form_gets_compiled_stretches(tmp_path, monkeypatch):
    """The rest (here a reference blended from the start pose, a run paced to the wall clock, a model
    Pinocchio's algorithms serve) runs every cycle in the loop's Python, as before."""
    from hilctl import rigidbody

    def stretches(*overrides, **kwargs):
        lp = load_profile("sim", [f"log.dir={tmp_path}", "duration_s=0.1", *overrides])
        return Experiment(lp, "e-e-nftsmc", **kwargs).stretches

    assert stretches() is not None
    assert stretches("trajectory.blend_s=0.5") is None
    assert stretches(paced=True) is None

    def refuse(model):
        raise rigidbody.UnsupportedModel("forced: Pinocchio's path")

    monkeypatch.setattr(rigidbody.SerialChain, "of", staticmethod(refuse))
    assert stretches() is None


def test_a_ctrl_c_that_lands_in_a_compiled_stretch_leaves_every_cycle_it_counted_logged(tmp_path):
    """The signal arrives once the stretch's cycles are counted (the statistics, the clock) and before
    their rows are handed to the log: here, raised as the hand-over starts. Unheld, that stretch was
    counted and never logged."""
    import signal

    from hilctl.sweep import MemoryLog

    class Interrupted(MemoryLog):
        calls = 0

        def write_cycles(self, k, t, values):
            Interrupted.calls += 1
            if Interrupted.calls == 2:
                signal.raise_signal(signal.SIGINT)
            super().write_cycles(k, t, values)

    exp = Experiment(load_profile("sim", [f"log.dir={tmp_path}", "duration_s=3"]), "e-e-nftsmc")
    result = exp.run(log_type=Interrupted)
    assert result.outcome.interrupted and 0 < result.outcome.cycles < 3000
    assert exp.stats.count == result.outcome.cycles == result.log.cycles_written == exp.parts["clock"].k
    assert result.log.events[-1]["detail"] == f"{result.outcome.cycles} cycles"


def test_a_log_writer_that_dies_during_a_stretch_is_told_at_the_last_cycle_handed_to_it(tmp_path):
    from hilctl.sweep import MemoryLog

    class Dies(MemoryLog):
        def write_cycles(self, k, t, values):
            super().write_cycles(k, t, values)
            if self.cycles_written > 250:
                self.failed = OSError(28, "No space left on device")

    exp = Experiment(load_profile("sim", [f"log.dir={tmp_path}", "duration_s=1"]), "e-e-nftsmc")
    result = exp.run(log_type=Dies)
    fault = next(e for e in result.log.events if e["kind"] == "fault")
    assert "log writer failed" in result.outcome.reason and result.outcome.cycles == result.log.cycles_written
    last = int(result.log.data().k[-1])
    assert fault["detail"] == f"cycle {last}" and fault["t"] == last * exp.dt
