"""The parts of an experiment built from a validated profile: the robot, the simulated arm, the
observer, the controller and the reference. Both a run (hilctl.experiment) and an emulated arm
(hilctl.canrun, hilctl.emulator) build from here."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from hilctl import controllers as ctl
from hilctl import observers as obs
from hilctl.disturbance import Disturbance
from hilctl.errors import ProfileError
from hilctl.model import Robot, build_robot, load_urdf, urdf_path
from hilctl.plants.sim import SimPlant
from hilctl.profile import LoadedProfile, Profile
from hilctl.trajectory import Sine
from hilctl.uncertainty import draw


def per_joint(lp: LoadedProfile, key: str, n: int) -> np.ndarray:
    """The profile's per-joint value at dotted `key` as an n-vector: a scalar applies to every joint."""
    value = lp.profile
    for part in key.split("."):
        value = getattr(value, part)
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.size == 1:
        return np.full(n, arr.item())
    if arr.size != n:
        raise ProfileError(f"{lp.where(key)}: {arr.size} values, the robot has {n} joints")
    return arr


def load_robot(lp: LoadedProfile) -> Robot:
    p = lp.profile
    path = urdf_path(p.robot.urdf, lp.source.parent)
    nominal = load_urdf(path)
    drawn = draw(p.plant.uncertainty, p.seed, nominal.nv)
    identified = None
    if p.robot.nominal is not None:
        from hilctl.nominal import load_nominal

        file = Path(p.robot.nominal).expanduser()
        if not file.is_absolute():
            file = lp.source.parent / file if "robot.nominal" not in lp.overridden else file.absolute()

        def identified(model, names):
            return load_nominal(file, model, names, lp.where("robot.nominal"))

    return build_robot(
        nominal,
        path,
        armature=per_joint(lp, "robot.armature", nominal.nv),
        mass_scale=drawn["mass_scale"],
        inertia_scale=drawn["inertia_scale"],
        armature_scale=drawn["armature_scale"],
        identified=identified,
    )


def _dynamics(robot: Robot) -> obs.NominalDynamics:
    return obs.NominalDynamics(robot.nominal, robot.friction)


def _han_eso(p: Profile, robot: Robot, dt: float) -> obs.Observer:
    c = p.observer.eso
    return obs.HanESO(_dynamics(robot), dt, c.omega0, c.alpha1, c.alpha2, c.delta)


# Every observer a profile may name (observer.kind, besides "auto": the controller preset's), and how it is
# built from the profile; tests/test_profile.py checks these are exactly the profile's kinds.
OBSERVERS: dict[str, Callable[[Profile, Robot, float], obs.Observer]] = {
    "none": lambda p, robot, dt: obs.FiniteDifference(robot.n, dt),
    "eso": _han_eso,
    "ekf-eso": lambda p, robot, dt: obs.EkfEso(_dynamics(robot), dt, p.observer.kalman.omega0,
                                              p.observer.kalman.measurement_std),
    "kf-eso": lambda p, robot, dt: obs.KfEso(_dynamics(robot), dt, p.observer.kalman.omega0,
                                            p.observer.kalman.measurement_std),
}


def make_observer(kind: str, p: Profile, robot: Robot, dt: float) -> obs.Observer:
    build = OBSERVERS.get(kind)
    if build is None:  # an error, never a fallback: a study must run the observer it names
        raise ProfileError(f"observer {kind!r}: unknown; expected one of {', '.join(OBSERVERS)}")
    return build(p, robot, dt)


def make_controller(name: str, lp: LoadedProfile, robot: Robot) -> ctl.Controller:
    from hilctl.registry import CONTROLLERS

    strategy = CONTROLLERS.get(name)
    if strategy is None:  # an error, never a fallback: a study must run the strategy it names
        raise ProfileError(f"controller {name!r}: unknown; expected one of {', '.join(CONTROLLERS)}")
    return strategy.builder()(name, lp, robot)


# The builders hilctl.registry.CONTROLLERS names for hilctl's own strategies.
def classic_nftsmc(name: str, lp: LoadedProfile, robot: Robot) -> ctl.Controller:
    r = lp.profile.controller.reaching
    return _nftsmc(name, lp, robot, ctl.ClassicReaching(r.epsilon, r.k))


def improved_nftsmc(name: str, lp: LoadedProfile, robot: Robot) -> ctl.Controller:
    r = lp.profile.controller.reaching
    return _nftsmc(name, lp, robot, ctl.ImprovedReaching(r.epsilon, r.k, r.gain_rate, r.eta, r.boundary))


def _nftsmc(name: str, lp: LoadedProfile, robot: Robot, reaching) -> ctl.Controller:
    surface = ctl.Surface(**lp.profile.controller.surface.model_dump())
    return ctl.Nftsmc(robot.nominal, name, surface, reaching, friction=robot.friction)


def computed_torque_pd(name: str, lp: LoadedProfile, robot: Robot) -> ctl.Controller:
    return ctl.ComputedTorquePD(robot.nominal, per_joint(lp, "controller.ctc.kp", robot.n),
                                per_joint(lp, "controller.ctc.kd", robot.n), friction=robot.friction)


def make_plant(lp: LoadedProfile, robot: Robot, dt: float) -> SimPlant:
    p = lp.profile
    n, pl = robot.n, p.plant
    d = p.disturbance
    drawn = draw(pl.uncertainty, p.seed, n)
    try:
        disturbance = Disturbance(d.kind, n, d.scale, per_joint(lp, "disturbance.values", n),
                                  drawn["disturbance_phase"])
    except ValueError as exc:
        raise ProfileError(f"{lp.where('disturbance.kind')}: {exc}") from None
    return SimPlant(
        robot,
        dt=dt,
        substeps=pl.substeps,
        disturbance=disturbance,
        viscous=per_joint(lp, "plant.friction.viscous", n) * drawn["viscous_scale"],
        coulomb=per_joint(lp, "plant.friction.coulomb", n) * drawn["coulomb_scale"],
        coulomb_velocity=pl.friction.coulomb_velocity,
        noise_std=pl.noise_std,
        quantization=pl.quantization,
        rng=np.random.default_rng(p.seed),
        q0=per_joint(lp, "plant.q0", n),
        v0=per_joint(lp, "plant.v0", n),
    )


def make_trajectory(lp: LoadedProfile, n: int) -> Sine:
    return Sine(*(per_joint(lp, f"trajectory.{key}", n)
                  for key in ("amplitude", "omega", "phase", "offset")))
