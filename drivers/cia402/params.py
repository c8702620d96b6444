"""The CiA 402 driver's `driver.params` (listed in the package's docstring), validated into a Cia402Config."""

from collections.abc import Mapping
from typing import Annotated, Any, ClassVar

from hilctl_drivers.cia402.protocol import I16_MAX
from hilctl_drivers.common import (
    Direction,
    DriverParams,
    Flag,
    Offset,
    Watchdog,
    default,
    id_list,
    integer,
    integers,
    invalid,
    per_joint,
    positive,
    required,
    seconds,
)
from pydantic import Field, model_validator

HOST_ID = "expected the host's own node-ID for its heartbeat, 1..127, none of node_ids"
# Optional fields validate an explicit null too: only an absent key takes the default.
Scale = Annotated[tuple[float, ...], per_joint(positive())]
OptionalScale = Annotated[tuple[float, ...] | None, per_joint(positive())]


class Cia402Config(DriverParams):
    driver: ClassVar[str] = "CiA 402"
    node_ids: Annotated[tuple[int, ...], id_list(1, 127, "node-ID", hex_ids=False)] = Field(
        description="a list of {n} CANopen node-IDs, 1..127")
    # None: read 0x6076 from each drive
    rated_torque_mNm: Annotated[tuple[int, ...] | None, per_joint(
        integers(1, 0xFFFFFFFF, "the motor rated torque 0x6076 in mNm"), cast=int)] = None
    max_torque_permille: Annotated[tuple[int, ...], per_joint(
        integers(1, I16_MAX, "‰ of the rated torque (0x6072)"), cast=int)] = default(1000)
    # No default: a wrong scale would feed the controller a wrong pose.
    counts_per_rad: Scale = Field(description="position increments per rad, one value or a list of {n}")
    velocity_pdo: Flag = False
    counts_per_rad_per_s: OptionalScale = None
    direction: Direction = default(1)
    offset: Offset = default(0.0)
    step_timeout_s: Annotated[float, seconds(60)] = 0.5
    watchdog_s: Watchdog = None
    # The host's node-ID for its heartbeat, which each drive's watchdog watches.
    heartbeat_node_id: Annotated[int, integer(1, 127, HOST_ID)] = 127

    @model_validator(mode="after")
    def _consistent(self):
        if self.velocity_pdo and self.counts_per_rad_per_s is None:
            raise required("counts_per_rad_per_s", "with velocity_pdo: true (0x606C units per rad/s, one value or a "
                                                   f"list of {len(self.node_ids)})")
        if self.heartbeat_node_id in self.node_ids:
            raise invalid(HOST_ID, self.heartbeat_node_id, "heartbeat_node_id")
        return self


KEYS = tuple(Cia402Config.model_fields)  # in the order the unknown-key error lists them


def parse_params(params: Mapping[str, Any] | None, n_joints: int) -> Cia402Config:
    """Validate the profile's driver.params; every error names the key and the bad value."""
    return Cia402Config.parse(params, n_joints)
