"""Robot models: the nominal model the controller and observer know, and the 'true' arm the plant is.

Pinocchio's `Model` is shared and never mutated after construction; every consumer creates its own
`Data` (observer, controller and plant each hold one), so nothing aliases between them.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from hilctl.errors import ModelError

BUILTIN_MODELS = ("ur5", "arm6_dm")


def urdf_path(name_or_path: str, relative_to: Path | None = None) -> Path:
    """A builtin model name (e.g. 'ur5') or a URDF path, relative paths taken from the profile's folder."""
    if name_or_path in BUILTIN_MODELS:
        return Path(str(resources.files("hilctl.models") / f"{name_or_path}.urdf"))
    path = Path(name_or_path).expanduser()
    if not path.is_absolute() and relative_to is not None:
        path = relative_to / path
    return path


def load_urdf(path: Path) -> pin.Model:
    if not path.is_file():
        raise ModelError(f"robot URDF not found: {path} (builtin models: {', '.join(BUILTIN_MODELS)})")
    try:
        model = pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"invalid URDF {path}: {first_line}") from None
    if model.nq != model.nv:
        raise ModelError(f"URDF {path}: only revolute/prismatic joints are supported (nq={model.nq}, nv={model.nv})")
    if model.nv == 0:
        raise ModelError(f"URDF {path}: the model has no movable joints")
    return model


def scaled_copy(model: pin.Model, mass_scale: float, inertia_scale: float) -> pin.Model:
    """A copy whose link masses and rotational inertias (about each COM) are scaled; COMs stay put."""
    true = pin.Model(model)
    for i in range(1, true.njoints):
        inertia = true.inertias[i]
        true.inertias[i] = pin.Inertia(
            inertia.mass * mass_scale,
            inertia.lever.copy(),
            inertia.inertia * inertia_scale,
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
class Robot:
    """Nominal and true models of one arm, with the joint names and URDF limits."""

    nominal: pin.Model
    true: pin.Model
    joint_names: tuple[str, ...]
    limits: Limits
    source: Path

    @property
    def n(self) -> int:
        return self.nominal.nv


def build_robot(
    nominal: pin.Model,
    source: Path,
    armature: np.ndarray,
    mass_scale: float = 1.0,
    inertia_scale: float = 1.0,
) -> Robot:
    """The nominal model (with rotor armature) and a true copy with scaled masses and inertias."""
    nominal = pin.Model(nominal)
    nominal.armature = np.asarray(armature, dtype=float)
    true = scaled_copy(nominal, mass_scale, inertia_scale)
    names = tuple(nominal.names[1:])
    return Robot(nominal, true, names, Limits.of(nominal), source)
