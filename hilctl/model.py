"""Robot models: the nominal model the controller and observer know, and the 'true' arm the plant is.

Pinocchio's `Model` is shared and never mutated after construction; every consumer creates its own
`Data` (observer, controller and plant each hold one), so nothing aliases between them.
"""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from hilctl.errors import ModelError
from hilctl.safeio import is_regular_file, read_regular

BUILTIN_MODELS = ("ur5", "arm6_dm")


def urdf_path(name_or_path: str, relative_to: Path | None = None) -> Path:
    """A builtin model name (e.g. 'ur5') or a URDF path, relative paths taken from the profile's folder."""
    if name_or_path in BUILTIN_MODELS:
        return Path(str(resources.files("hilctl.models") / f"{name_or_path}.urdf"))
    path = Path(name_or_path).expanduser()
    if not path.is_absolute() and relative_to is not None:
        path = relative_to / path
    return path


MAX_URDF_BYTES = 10_000_000
INERTIA_KEYS = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


def _number(text: str | None) -> float | None:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def check_inertials(raw: bytes, path: Path) -> None:
    """Every link's inertial element, as the controller will rely on it. urdfdom reads a mass or an
    inertia it cannot parse (`${m}`, `nan`) as 0 and discards its message, and accepts a negative mass;
    Pinocchio then refuses a non-positive-definite inertia with a bare RuntimeError. Each is named here."""
    try:
        root = ET.fromstring(raw)
    except ET.ParseError:
        return  # not XML: the URDF parser says why, in its own words (load_urdf)
    for link in root.iter("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue  # a massless link (a base, a tool frame) is allowed
        name = link.get("name", "?")
        where = f"URDF {path}: link {name!r}"
        mass_el = inertial.find("mass")
        mass = _number(None if mass_el is None else mass_el.get("value"))
        if mass is None:
            shown = "missing" if mass_el is None else repr(mass_el.get("value"))
            raise ModelError(f"{where}: inertial mass {shown} is not a finite number")
        if mass < 0:
            raise ModelError(f"{where}: negative mass {mass:g} kg")
        origin = inertial.find("origin")
        for attr in ("xyz", "rpy"):
            text = None if origin is None else origin.get(attr)
            if text is not None and (len(text.split()) != 3 or any(_number(x) is None for x in text.split())):
                raise ModelError(f"{where}: inertial origin {attr}={text!r} is not three finite numbers")
        inertia_el = inertial.find("inertia")
        values = {k: _number(None if inertia_el is None else inertia_el.get(k)) for k in INERTIA_KEYS}
        bad = [k for k, v in values.items() if v is None]
        if bad:
            shown = "missing" if inertia_el is None or inertia_el.get(bad[0]) is None else repr(inertia_el.get(bad[0]))
            raise ModelError(f"{where}: inertia {bad[0]} {shown} is not a finite number")
        v = values
        tensor = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]],
                           [v["ixz"], v["iyz"], v["izz"]]])
        lowest = float(np.linalg.eigvalsh(tensor)[0])
        if lowest < -1e-12 * max(1.0, float(np.abs(tensor).max())):
            raise ModelError(f"{where}: the inertia tensor is not positive semi-definite (smallest eigenvalue "
                             f"{lowest:g} kg·m²)")


def load_urdf(path: Path) -> pin.Model:
    if not is_regular_file(path):
        if path.exists():
            raise ModelError(f"robot URDF {path}: not a regular file")
        raise ModelError(f"robot URDF not found: {path} (builtin models: {', '.join(BUILTIN_MODELS)})")
    try:
        check_inertials(read_regular(path, MAX_URDF_BYTES), path)
    except OSError as exc:
        raise ModelError(f"robot URDF {path}: cannot read: {exc.strerror or exc}") from None
    try:
        with _native_stderr() as parser_said:
            model = pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:
        # urdfdom writes the real reason to the C stderr ("Error: ... at line N in model.cpp"); Pinocchio's
        # exception only says the file is not valid.
        said = [line.strip() for line in parser_said() if line.strip().startswith("Error:")]
        why = said[0].removeprefix("Error:").strip() if said else (str(exc).strip().splitlines() or [""])[0]
        raise ModelError(f"invalid URDF {path}: {why or type(exc).__name__}") from None
    if model.nq != model.nv:
        raise ModelError(f"URDF {path}: only revolute/prismatic joints are supported (nq={model.nq}, nv={model.nv})")
    if model.nv == 0:
        raise ModelError(f"URDF {path}: the model has no movable joints")
    check_limits(model, path)
    return model


def check_limits(model: pin.Model, path: Path) -> None:
    """Limits that safety relies on: lower < upper, and positive velocity and effort limits."""
    names = model.names[1:]
    lo, hi = np.asarray(model.lowerPositionLimit), np.asarray(model.upperPositionLimit)
    for j in range(model.nv):
        if not lo[j] < hi[j]:
            raise ModelError(f"URDF {path}: joint {names[j]} has inverted position limits "
                             f"(lower {lo[j]:g} ≥ upper {hi[j]:g})")
        for what, limit in (("velocity", model.velocityLimit[j]), ("effort", model.effortLimit[j])):
            if not limit > 0:
                raise ModelError(f"URDF {path}: joint {names[j]} has {what} limit {limit:g}; it must be positive")


@contextmanager
def _native_stderr():
    """Capture what native code writes to file descriptor 2 inside the block; yields a function that
    returns those lines (read after the block)."""
    lines: list[str] = []
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to capture
        yield lambda: lines
        return
    with tempfile.TemporaryFile(mode="w+b") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lambda: lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines.extend(sink.read().decode("utf-8", "replace").splitlines())


def scaled_copy(model: pin.Model, mass_scale, inertia_scale) -> pin.Model:
    """A copy whose link masses and rotational inertias (about each COM) are scaled, by one factor or one
    per link (the body each joint moves); COMs stay put."""
    true = pin.Model(model)
    links = true.njoints - 1
    masses = np.broadcast_to(np.asarray(mass_scale, float), links)
    inertias = np.broadcast_to(np.asarray(inertia_scale, float), links)
    for i in range(1, true.njoints):
        inertia = true.inertias[i]
        true.inertias[i] = pin.Inertia(
            inertia.mass * float(masses[i - 1]),
            inertia.lever.copy(),
            inertia.inertia * float(inertias[i - 1]),
        )
    return true


@dataclass(frozen=True)
class Limits:
    """Per-joint limits from the URDF (rad, rad/s, N·m)."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray

    @classmethod
    def of(cls, model: pin.Model) -> Limits:
        return cls(
            q_min=np.array(model.lowerPositionLimit, dtype=float),
            q_max=np.array(model.upperPositionLimit, dtype=float),
            v_max=np.array(model.velocityLimit, dtype=float),
            tau_max=np.array(model.effortLimit, dtype=float),
        )


@dataclass(frozen=True)
class JointFriction:
    """τ_f = Fv·q̇ + Fc·tanh(q̇/v_c) per joint: the nominal model's friction (an identified one)."""

    viscous: np.ndarray
    coulomb: np.ndarray
    velocity: float  # v_c, rad/s

    def torque(self, v: np.ndarray) -> np.ndarray:
        return self.viscous * v + self.coulomb * np.tanh(v / self.velocity)

    def slope(self, v: np.ndarray) -> np.ndarray:
        """∂τ_f/∂q̇ per joint."""
        return self.viscous + self.coulomb / self.velocity * (1.0 - np.tanh(v / self.velocity) ** 2)


@dataclass(frozen=True)
class Robot:
    """Nominal and true models of one arm, with the joint names and URDF limits. `friction`: the
    nominal model's joint friction, None (none modelled) unless a nominal-model file gives it."""

    nominal: pin.Model
    true: pin.Model
    joint_names: tuple[str, ...]
    limits: Limits
    source: Path
    friction: JointFriction | None = None

    @property
    def n(self) -> int:
        return self.nominal.nv


def build_robot(
    nominal: pin.Model,
    source: Path,
    armature: np.ndarray,
    mass_scale=1.0,
    inertia_scale=1.0,
    armature_scale=1.0,
    identified: Callable[[pin.Model, tuple[str, ...]], tuple[pin.Model, JointFriction]] | None = None,
) -> Robot:
    """The nominal model (with rotor armature) and a true copy with scaled masses, inertias and armature
    (each a factor, or one per link). identified: gives the controller's nominal model and friction from
    the URDF's model (a nominal-model file); the true arm stays the URDF's, scaled."""
    nominal = pin.Model(nominal)
    nominal.armature = np.asarray(armature, dtype=float)
    true = scaled_copy(nominal, mass_scale, inertia_scale)
    true.armature = nominal.armature * np.broadcast_to(np.asarray(armature_scale, float), nominal.nv)
    names = tuple(nominal.names[1:])
    friction = None
    if identified is not None:
        nominal, friction = identified(nominal, names)
    return Robot(nominal, true, names, Limits.of(nominal), source, friction)
