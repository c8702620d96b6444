"""`hilctl identify`: excite the arm with a Fourier-series trajectory through the same loop as any run
(a computed-torque PD on the profile's nominal model tracks it), estimate the base parameters with
friction and armature from the log, check them, and write a nominal-model file; then validate the
model on a second trajectory. The math is in hilctl.identification and hilctl.excitation."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from hilctl import excitation as ex
from hilctl import identification as idf
from hilctl.builders import load_robot, per_joint
from hilctl.errors import HilctlError
from hilctl.experiment import Experiment, RunResult, log_path_for
from hilctl.log_reader import LogData
from hilctl.model import JointFriction, Robot
from hilctl.nominal import nominal_document
from hilctl.profile import LoadedProfile

TRACKING = "ctc-pd"  # the identification runs' controller: not the one being identified
BASE_SAMPLES = 100  # random states whose stacked regressor gives the base parameters
COULOMB_VELOCITIES = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2)  # rad/s, tried when identify.coulomb_velocity is None
DESIGN_COULOMB_VELOCITY = 0.02  # for the excitation's conditioning (the Coulomb columns barely depend on it)


def run_profile(lp: LoadedProfile, duration_s: float) -> LoadedProfile:
    """The profile of an identification run: the tracking controller without an observer, and no
    injected test disturbance (it is not part of the arm, and would bias the estimate)."""
    p = lp.profile.model_copy(deep=True)
    p.controllers = [TRACKING]
    p.observer.kind = "none"
    p.disturbance.kind = "none"
    p.duration_s = duration_s
    return LoadedProfile(profile=p, source=lp.source, overridden=lp.overridden)


@dataclass
class Plan:
    lp: LoadedProfile  # the identification run's
    lp_validation: LoadedProfile
    robot: Robot  # the tracking controller's model
    prior: np.ndarray  # φ of the URDF's model with the profile's armature and no friction
    base: idf.BaseParameters
    excitation: ex.Design
    validation: ex.Design
    bounds: ex.Bounds


def one_blas_thread():
    """The estimate's matrices are small (≈ 1000 × 50): BLAS threads only fight over them, and on a busy
    machine that made a least-squares solve 100 times slower (5 s against 0.05 s, measured)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def plan(lp: LoadedProfile) -> Plan:
    """The excitation and the validation trajectory, designed on the nominal model from the start pose
    (plant.q0: on a CAN arm, the pose it must stand in; the run checks it)."""
    with one_blas_thread():
        return _plan(lp)


def _plan(lp: LoadedProfile) -> Plan:
    c = lp.profile.identify
    rng = np.random.default_rng(lp.profile.seed)
    excite_lp = run_profile(lp, c.periods * c.period_s)
    robot = load_robot(excite_lp)
    n = robot.n
    urdf_only = excite_lp.model_copy(deep=True)
    urdf_only.profile.robot.nominal = None
    prior_model = load_robot(urdf_only).nominal
    prior = idf.standard_parameters(prior_model, np.zeros(n), np.zeros(n))
    coulomb_design = c.coulomb_velocity or DESIGN_COULOMB_VELOCITY
    base = idf.base_parameters(robot.nominal, robot.joint_names, coulomb_design, rng, BASE_SAMPLES)
    p = lp.profile
    tau_max = robot.limits.tau_max if p.safety.torque_limit is None else per_joint(lp, "safety.torque_limit", n)
    q0 = per_joint(lp, "plant.q0", n)
    lim = robot.limits
    bounds = ex.limit_bounds(q0, lim.q_min, lim.q_max, lim.v_max, tau_max, c.amplitude, c.speed, c.torque_margin)
    try:
        design = ex.design_excitation(robot.nominal, base, q0, bounds, c.period_s, c.harmonics,
                                      coulomb_design, rng, c.candidates, c.refinements)
        validation = ex.design_excitation(robot.nominal, base, q0, bounds, c.period_s, c.harmonics,
                                          coulomb_design, rng, max(1, c.candidates // 4), 0)
    except ValueError as exc:
        raise HilctlError(f"{lp.where('identify')}: {exc}") from None
    return Plan(excite_lp, run_profile(lp, c.period_s), robot, prior, base, design, validation, bounds)


class StartPose:
    """The excitation, refusing to start from a pose other than the one it was designed for (its limits
    hold from there): the loop calls start_from with the measured pose before the first command."""

    TOLERANCE = 0.05  # rad

    def __init__(self, trajectory: ex.FourierTrajectory):
        self.trajectory = trajectory
        self.sample = trajectory.sample

    def start_from(self, q0: np.ndarray) -> None:
        off = np.abs(np.asarray(q0) - self.trajectory.q0)
        if off.max() > self.TOLERANCE:
            from hilctl.errors import SafetyFault

            j = int(off.argmax())
            raise SafetyFault(f"joint {j + 1} stands {off[j]:.3f} rad from the excitation's start pose "
                              f"(plant.q0); move the arm there first")
        self.trajectory.start_from(q0)


def experiment(lp: LoadedProfile, trajectory: ex.FourierTrajectory, emulate, interface, channel) -> Experiment:
    return Experiment(lp, TRACKING, emulate, interface, channel, trajectory=StartPose(trajectory))


def run_logged(exp: Experiment, what: str, progress: Callable[[int], None] | None) -> RunResult:
    path = log_path_for(exp.log_dir, exp.lp.source.stem, what, datetime.now(timezone.utc))
    result = exp.run(progress, log_path=path)
    if result.outcome.fault and not result.outcome.interrupted:  # an interrupt is the caller's to say
        raise HilctlError(f"the {what} run stopped: {result.outcome.reason} (log: {result.log_path})")
    return result


@dataclass
class Validation:
    t: np.ndarray
    measured: np.ndarray
    identified: np.ndarray
    original: np.ndarray

    def rms(self, predicted: np.ndarray) -> np.ndarray:
        return np.sqrt(np.mean((predicted - self.measured) ** 2, axis=0))

    @property
    def torque_rms(self) -> np.ndarray:
        return np.sqrt(np.mean(self.measured**2, axis=0))


@dataclass
class Identified:
    plan: Plan
    estimate: idf.Estimate
    fit: idf.Consistent
    problems: list[str]  # what is still inconsistent after the projection (then nothing is written)
    validation: Validation
    filter_hz: float
    samples: int
    coulomb_velocity: float


def filter_hz(lp: LoadedProfile) -> float:
    c = lp.profile.identify
    return c.filter_hz if c.filter_hz is not None else 5.0 * c.harmonics / c.period_s


def samples_of(log: LogData, lp: LoadedProfile) -> idf.Samples:
    lag = 1 if log.metadata.get("plant") == "can" else 0
    try:
        return idf.prepare(log.t, log.fields["q_meas"], log.fields["tau_applied"], lp.profile.rate_hz,
                           filter_hz(lp), lag)
    except ValueError as exc:
        raise HilctlError(f"{log.path}: {exc}") from None


def estimate(plan: Plan, excitation_log: LogData, validation_log: LogData) -> Identified:
    with one_blas_thread():
        return _estimate(plan, excitation_log, validation_log)


def _estimate(plan: Plan, excitation_log: LogData, validation_log: LogData) -> Identified:
    c = plan.lp.profile.identify
    model, names, base = plan.robot.nominal, plan.robot.joint_names, plan.base
    s = samples_of(excitation_log, plan.lp)
    fits = []
    for vc in (COULOMB_VELOCITIES if c.coulomb_velocity is None else (c.coulomb_velocity,)):
        Yb = base.reduce(idf.stacked_regressor(model, s.q, s.v, s.a, vc, s.coulomb(vc)))
        est = idf.weighted_least_squares(Yb, s.tau)
        fits.append((float(np.sum((est.residual_rms / est.torque_rms) ** 2)), vc, est))  # relative residual²
    _, coulomb_velocity, est = min(fits, key=lambda fit: fit[0])
    fit = idf.consistent_parameters(base, est, plan.prior, len(names))
    sv = samples_of(validation_log, plan.lp)
    Yv = base.reduce(idf.stacked_regressor(model, sv.q, sv.v, sv.a, coulomb_velocity, sv.coulomb(coulomb_velocity)))
    validation = Validation(sv.t, sv.tau, Yv @ base.of(fit.phi), Yv @ base.of(plan.prior))
    return Identified(plan, est, fit, idf.consistency_problems(fit.phi, names), validation, filter_hz(plan.lp),
                      len(s.t), coulomb_velocity)


def document(result: Identified, logs: tuple[Path, Path], profile: LoadedProfile) -> dict:
    plan, est, v = result.plan, result.estimate, result.validation
    c = plan.lp.profile.identify
    model, viscous, coulomb = idf.apply_parameters(plan.robot.nominal, result.fit.phi)
    friction = JointFriction(viscous, coulomb, result.coulomb_velocity)
    names = list(plan.robot.joint_names)
    info = {
        "profile": str(profile.source),
        "urdf": str(plan.robot.source),
        "logs": {"excitation": str(logs[0]), "validation": str(logs[1])},
        "excitation": {"period_s": c.period_s, "periods": c.periods, "harmonics": c.harmonics,
                       "condition_number": round(plan.excitation.condition, 3)},
        "filter_hz": result.filter_hz,
        "coulomb_velocity": result.coulomb_velocity,
        "samples": result.samples,
        "weighted_condition_number": round(est.condition, 3),
        "consistency": ("projected onto physically consistent parameters, the base parameters moved by "
                        f"{result.fit.shift:.3f} standard deviations (RMS)" if result.fit.projected
                        else "consistent as estimated"),
        "base_parameters": [{"name": name, "value": float(b), "std": float(sd)}
                            for name, b, sd in zip(plan.base.names, est.beta, est.std, strict=True)],
        "fit_residual_rms": dict(zip(names, map(float, est.residual_rms), strict=True)),
        "validation_error_rms": dict(zip(names, map(float, v.rms(v.identified)), strict=True)),
        "validation_error_rms_original": dict(zip(names, map(float, v.rms(v.original)), strict=True)),
        "validation_torque_rms": dict(zip(names, map(float, v.torque_rms), strict=True)),
    }
    return nominal_document(model, plan.robot.joint_names, friction, info)


def write_text(path: Path, text: str) -> None:
    """Replace `path` whole (a reader never sees half a file; a link there is replaced, not followed)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise HilctlError(f"cannot write {path}: {exc.strerror or exc}") from None
