"""What a CAN driver is, and how hilctl finds one by name.

A driver knows frames and joint values, never controllers or observers. The host side (`Driver`)
builds each cycle's command frames and decodes replies without I/O; only bring-up and shut-down may
talk over the transport (an SDO, a state machine walked over a few exchanges). The device side
(`Device`) is what `hilctl emulate` serves: it answers frames the way the hardware does.

Drivers are discovered through the entry-point group `hilctl.drivers` (name → a module that defines
`DRIVER` and `DEVICE`), so a user can ship a driver for their own arm as a separate package.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from numbers import Real
from typing import Any, ClassVar, Protocol

import can
import numpy as np

from hilctl.errors import HilctlError

ENTRY_POINT_GROUP = "hilctl.drivers"


def frame_bits(n_bytes: int, worst_case: bool = True) -> int:
    """Bits of one classic CAN 2.0A data frame on the wire, with the 3-bit intermission: 44 + 8n, plus
    at worst one stuff bit per 4 of the 34 + 8n bits from SOF to the CRC. For drivers' bits_per_cycle."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {n_bytes}")
    return 44 + 8 * n_bytes + 3 + ((34 + 8 * n_bytes - 1) // 4 if worst_case else 0)


class DriverError(HilctlError):
    """A driver's configuration is invalid, or the arm refused to come up."""


def param_error(key: str, value: Any, why: str) -> DriverError:
    """The one-line error of a bad driver parameter, naming its profile key and value."""
    return DriverError(f"driver.params.{key}: {why} (got {value!r})")


def param_number(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise param_error(key, value, "expected a finite number")
    return float(value)


def param_per_joint(params: Mapping, key: str, n: int, default: Any = None) -> list[float] | None:
    """One number for every joint, or a list of n; None when absent and there is no default."""
    if key not in params:
        return None if default is None else [default] * n
    value = params[key]
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise param_error(key, value, f"expected one value or a list of {n}, got {len(value)} values")
        return [param_number(key, x) for x in value]
    return [param_number(key, value)] * n


class DecodeError(Exception):
    """A frame from one of the arm's IDs that cannot be decoded (wrong length, bad content)."""


@dataclass
class JointState:
    """One joint's feedback, in SI units at the joint (rad, rad/s, N·m)."""

    q: float
    v: float
    tau: float
    status: int = 0  # the protocol's raw status code
    fault: str | None = None  # None when the motor reports no fault
    temperatures: tuple[float, ...] = ()  # °C, whatever the protocol reports


@dataclass
class CycleFrames:
    """What one control cycle puts on the bus and what it expects back."""

    frames: list[can.Message]
    expected: int  # replies to wait for


class Transport(Protocol):
    """The I/O a driver may use during bring-up and shut-down (see hilctl.plants.can.CanTransport)."""

    def send(self, frames: list[can.Message]) -> None: ...

    def collect(self, driver: Driver, expected: int, timeout_s: float) -> dict[int, JointState]: ...


class Driver(abc.ABC):
    """Host side of one arm's protocol. `params` is the profile's `driver.params` mapping."""

    name: ClassVar[str]

    def __init__(self, params: dict[str, Any], n_joints: int):
        self.params, self.n = params, n_joints

    @abc.abstractmethod
    def cycle(self, tau: np.ndarray) -> CycleFrames:
        """This cycle's frames commanding joint torques tau (N·m), already shaped and limited."""

    @abc.abstractmethod
    def decode(self, msg: can.Message) -> tuple[int, JointState] | None:
        """(joint index, state) for a reply of this arm, None for a frame that is not this arm's
        feedback; raises DecodeError for a frame on the arm's reply IDs that cannot be read."""

    @abc.abstractmethod
    def reply_filters(self) -> list[dict]:
        """python-can filters ({"can_id", "can_mask", "extended"}) that pass this arm's replies."""

    @abc.abstractmethod
    def bits_per_cycle(self) -> int:
        """Bus bits one cycle costs, both directions, with worst-case bit stuffing."""

    @abc.abstractmethod
    def bring_up(self, transport: Transport) -> dict[int, JointState]:
        """Configure and enable torque with zero command; return each joint's state. Raises DriverError."""

    @abc.abstractmethod
    def shut_down(self, transport: Transport) -> None:
        """Command zero torque, then disable every motor. Must not raise: it runs on every stop."""

    def probe(self, transport: Transport) -> dict[int, JointState]:
        """Each joint's state without enabling torque (for the preflight). Default: nothing known."""
        return {}


class Device(abc.ABC):
    """Device side of the protocol, for the emulator: frames in, reply frames out."""

    name: ClassVar[str]

    def __init__(self, params: dict[str, Any], n_joints: int):
        self.params, self.n = params, n_joints

    @abc.abstractmethod
    def handle(self, msg: can.Message, arm: EmulatedArm) -> list[can.Message]:
        """Apply one received frame to the emulated arm and return the replies the hardware would send."""

    def request_filters(self) -> list[dict] | None:
        """python-can filters that pass every frame this device answers (None: every frame). The
        emulator's bus is opened with them, so on SocketCAN the kernel drops the rest."""
        return None


class EmulatedArm(Protocol):
    """What a Device sees of the simulated arm behind it (see hilctl.emulator)."""

    def state(self, joint: int) -> tuple[float, float, float]:
        """(q, v, tau) of a joint now: the state from before the command being handled."""

    def set_torque(self, joint: int, tau: float) -> None: ...

    def set_enabled(self, joint: int, enabled: bool) -> None: ...

    def enabled(self, joint: int) -> bool: ...

    def zero_position(self, joint: int) -> None: ...

    def fault(self, joint: int) -> str | None:
        """An injected fault on this joint, by name (e.g. 'overcurrent'), or None."""


@dataclass
class DriverInfo:
    name: str
    driver: type[Driver]
    device: type[Device] | None
    source: str = field(default="")
    injectable_faults: frozenset[str] | None = None  # motor-fault names the emulated device reports, normalised


def available() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def load(name: str) -> DriverInfo:
    """The driver called `name`; an unknown name lists the known ones."""
    points = available()
    if name not in points:
        known = ", ".join(sorted(points)) or "none installed"
        raise DriverError(f"unknown driver {name!r}; known drivers: {known}")
    module = points[name].load()
    return DriverInfo(name, module.DRIVER, getattr(module, "DEVICE", None), points[name].value,
                      getattr(module, "INJECTABLE_FAULTS", None))
