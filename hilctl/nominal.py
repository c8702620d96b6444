"""The nominal-model file (`robot.nominal: FILE`): each joint's link inertia, armature and friction, as
`hilctl identify` writes them, applied to the URDF's kinematics for the observer and the controller.
The simulated arm's true model is not affected.

    format: hilctl-nominal-1
    coulomb_velocity: 0.02          # rad/s, the smoothing of sign(q̇) in the friction model
    joints:
      shoulder_pan_joint:
        mass: 3.7                   # kg, the link the joint moves (fixed children merged)
        com: [0, 0, 0]              # m, in the joint's frame
        inertia: [ixx, ixy, iyy, ixz, iyz, izz]   # kg·m², about the centre of mass, joint frame axes
        armature: 0.4               # kg·m², reflected rotor inertia
        viscous: 0.8                # N·m·s/rad
        coulomb: 1.5                # N·m
    identification: {...}           # how it was obtained (read by people, ignored on load)
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import pinocchio as pin
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from hilctl.errors import ProfileError
from hilctl.identification import consistency_problems
from hilctl.model import JointFriction
from hilctl.profile import HUGE, _describe, read_yaml_mapping

FORMAT = "hilctl-nominal-1"
Finite = Annotated[float, Field(ge=-HUGE, le=HUGE)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class JointEntry(_Strict):
    mass: Annotated[float, Field(gt=0, le=HUGE)]
    com: Annotated[list[Finite], Field(min_length=3, max_length=3)]
    inertia: Annotated[list[Finite], Field(min_length=6, max_length=6)]
    armature: Annotated[float, Field(ge=0, le=HUGE)] = 0.0
    viscous: Annotated[float, Field(ge=0, le=HUGE)] = 0.0
    coulomb: Annotated[float, Field(ge=0, le=HUGE)] = 0.0


class NominalFile(_Strict):
    format: Literal["hilctl-nominal-1"]
    coulomb_velocity: Annotated[float, Field(gt=0, le=1e3)] = 0.02
    joints: dict[str, JointEntry]
    identification: dict[str, Any] = {}


def joint_entry(inertia: pin.Inertia, armature: float, viscous: float, coulomb: float) -> dict:
    rot = inertia.inertia
    return {"mass": float(inertia.mass), "com": [float(x) for x in inertia.lever],
            "inertia": [float(rot[0, 0]), float(rot[0, 1]), float(rot[1, 1]), float(rot[0, 2]), float(rot[1, 2]),
                        float(rot[2, 2])],
            "armature": float(armature), "viscous": float(viscous), "coulomb": float(coulomb)}


def nominal_document(model: pin.Model, joint_names: tuple[str, ...], friction: JointFriction,
                     identification: dict) -> dict:
    joints = {name: joint_entry(model.inertias[i + 1], model.armature[i], friction.viscous[i], friction.coulomb[i])
              for i, name in enumerate(joint_names)}
    return {"format": FORMAT, "coulomb_velocity": float(friction.velocity), "joints": joints,
            "identification": identification}


def dump_nominal(document: dict) -> str:
    header = "# hilctl nominal model (robot.nominal): written by `hilctl identify`\n"
    return header + yaml.safe_dump(document, sort_keys=False, default_flow_style=None, width=110)


def load_nominal(path: Path, model: pin.Model, joint_names: tuple[str, ...], where: str) -> tuple[pin.Model,
                                                                                                   JointFriction]:
    """The URDF model with the file's inertias and armature, and the file's friction. `where` names the
    profile key that pointed here, for a file that is missing; a bad file is named with the key inside it."""
    if not path.is_file():
        raise ProfileError(f"{where}: nominal model file not found: {path}")
    data = read_yaml_mapping(path, "a nominal-model file")
    try:
        doc = NominalFile.model_validate(data)
    except ValidationError as exc:
        raise ProfileError(_describe(exc, path, {})) from None
    unknown = [name for name in doc.joints if name not in joint_names]
    if unknown:
        raise ProfileError(f"{path}: joints.{unknown[0]}: no such joint in the robot's URDF "
                           f"(joints: {', '.join(joint_names)})")
    missing = [name for name in joint_names if name not in doc.joints]
    if missing:
        raise ProfileError(f"{path}: joints.{missing[0]}: missing (the file must give every joint of the URDF)")
    out = pin.Model(model)
    n = len(joint_names)
    phi = np.zeros(13 * n)
    for i, name in enumerate(joint_names):
        e = doc.joints[name]
        ixx, ixy, iyy, ixz, iyz, izz = e.inertia
        about_com = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        inertia = pin.Inertia(e.mass, np.array(e.com), about_com)
        phi[10 * i:10 * i + 10] = inertia.toDynamicParameters()
        out.inertias[i + 1] = inertia
    problems = consistency_problems(phi, joint_names)
    if problems:
        joint, _, why = problems[0].partition(": ")
        raise ProfileError(f"{path}: joints.{joint}.inertia: {why}")
    out.armature = np.array([doc.joints[name].armature for name in joint_names])
    friction = JointFriction(np.array([doc.joints[name].viscous for name in joint_names]),
                             np.array([doc.joints[name].coulomb for name in joint_names]), doc.coulomb_velocity)
    return out, friction
