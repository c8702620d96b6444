"""The MIT driver's `driver.params` (listed in drivers/mit.py), validated into a MitConfig: a DamiaoConfig
or a ClassicConfig by `variant`, whose keys differ."""

from collections.abc import Mapping
from functools import cached_property
from typing import Annotated, Any, ClassVar

from hilctl_drivers.common import (
    Direction,
    DriverParams,
    Offset,
    Watchdog,
    default,
    id_list,
    integer,
    invalid,
    per_joint,
    positive,
    seconds,
)
from hilctl_drivers.mit_codec import DAMIAO_REGISTER_ID, Ranges
from pydantic import Field, field_validator, model_validator

from hilctl.driver import param_error, params_mapping

VARIANTS = ("damiao", "classic")

CanIds = Annotated[tuple[int, ...], id_list(0, 0x7FF, "ID", hex_ids=True)]
Limit = Annotated[tuple[float, ...], per_joint(positive())]
PER_JOINT = "one value or a list of {n}"


def _ids(ids: tuple[int, ...]) -> str:
    return ", ".join(f"0x{i:03X}" for i in ids)


class MitConfig(DriverParams):
    """What both variants have; `ranges` is each joint's MIT scaling."""

    driver: ClassVar[str] = "MIT"
    variant: str
    command_ids: CanIds = Field(description="a list of {n} IDs")
    # No defaults for p/v/t: a wrong torque scale silently multiplies every command.
    p_max: Limit = Field(description=PER_JOINT)
    v_max: Limit = Field(description=PER_JOINT)
    t_max: Limit = Field(description=PER_JOINT)
    kp_max: Limit = default(500.0)
    kd_max: Limit = default(5.0)
    direction: Direction = default(1)
    offset: Offset = default(0.0)
    reply_timeout_s: Annotated[float, seconds(10)] = 0.25  # the reply wait of bring-up, shut-down and probe
    watchdog_s: Watchdog = None

    @classmethod
    def unknown_key(cls) -> str:
        return f"unknown key for variant {cls.model_fields['variant'].default!r}; known keys: " + ", ".join(
            sorted(cls.model_fields))

    @cached_property
    def ranges(self) -> tuple[Ranges, ...]:
        return tuple(Ranges(*limits) for limits in zip(self.p_max, self.v_max, self.t_max, self.kp_max, self.kd_max,
                                                       strict=True))


class DamiaoConfig(MitConfig):
    """Replies on a per-motor MST_ID, routed by arbitration ID."""

    variant: str = "damiao"
    reply_ids: CanIds = Field(description="a list of {n} IDs")
    reply_dlc: ClassVar[int] = 8

    @field_validator("command_ids", "reply_ids")
    @classmethod
    def _not_the_register_id(cls, ids: tuple[int, ...], info) -> tuple[int, ...]:
        if DAMIAO_REGISTER_ID in ids:
            raise invalid("0x7FF is Damiao's register/refresh ID", list(ids))
        if info.field_name == "reply_ids" and 0 in ids:  # the vendor forbids it; 0x000 is also CANopen's NMT
            raise invalid("MST_ID 0x000 is not allowed", list(ids))
        return ids

    @model_validator(mode="after")
    def _replies_apart_from_commands(self):
        clash = sorted(set(self.reply_ids) & set(self.command_ids))
        if clash:
            raise invalid(f"ID(s) {_ids(clash)} are also command_ids", list(self.reply_ids), "reply_ids")
        return self


class ClassicConfig(MitConfig):
    """Replies on the host's master ID with the motor ID in data[0], routed by that byte."""

    variant: str = "classic"
    master_id: Annotated[int, integer(0, 0x7FF, "expected an integer ID in 0..0x7FF")] = 0
    reply_dlc: Annotated[int, integer(6, 8, "expected 6 (Mini Cheetah), 7 (Mini Cheetah with bus voltage) or 8 "
                                            "(AK with temperature and error)")] = 8

    @field_validator("command_ids")
    @classmethod
    def _one_byte(cls, ids: tuple[int, ...]) -> tuple[int, ...]:
        if max(ids) > 0xFF:  # replies carry the motor ID in data[0]: a larger one could not be routed
            raise invalid("expected integers in 0..0xFF: classic replies carry the motor ID in one byte", list(ids))
        return ids

    @model_validator(mode="after")
    def _master_apart_from_commands(self):
        if self.master_id in self.command_ids:
            raise invalid("the host/master ID is also one of command_ids", self.master_id, "master_id")
        return self

    @property
    def reply_ids(self) -> tuple[int, ...]:
        return (self.master_id,)


def parse_params(params: Mapping[str, Any] | None, n_joints: int) -> MitConfig:
    """Validate the profile's driver.params; every error names the key and the bad value."""
    variant = params_mapping(params, n_joints, "MIT").get("variant")
    if variant not in VARIANTS:
        raise param_error("variant", variant, f"expected one of {', '.join(VARIANTS)}")
    return (DamiaoConfig if variant == "damiao" else ClassicConfig).parse(params, n_joints)
