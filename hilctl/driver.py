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

from hilctl.errors import HilctlError, SafetyFault

ENTRY_POINT_GROUP = "hilctl.drivers"


def frame_bits(n_bytes: int, worst_case: bool = True) -> int:
    """Bits of one classic CAN 2.0A data frame on the wire, with the 3-bit intermission: 44 + 8n, plus
    at worst one stuff bit per 4 of the 34 + 8n bits from SOF to the CRC. For drivers' bits_per_cycle."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN carries 0..8 data bytes, not {n_bytes}")
    return 44 + 8 * n_bytes + 3 + ((34 + 8 * n_bytes - 1) // 4 if worst_case else 0)


# CAN FD data lengths (a DLC of 9..15 codes 12, 16, 20, 24, 32, 48, 64 bytes).
FD_LENGTHS = (*range(9), 12, 16, 20, 24, 32, 48, 64)


def fd_frame_bits(n_bytes: int, worst_case: bool = True) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one ISO CAN FD base-format (11-bit ID) data
    frame with bit-rate switching, with the 3-bit intermission (ISO 11898-1:2015).

    Nominal: SOF, ID 11, RRS, IDE, FDF, res, BRS = 17 bits before the switch; CRC delimiter, ACK slot,
    ACK delimiter, EOF 7, intermission 3 = 13 bits after it back. The switching bits (BRS, CRC delimiter)
    are counted whole at the slower rate. Data: ESI, DLC 4, 8n, stuff count 4 (3-bit Gray count and
    parity), CRC 17 (n <= 16) or 21, and the fixed stuff bits of the CRC field: one before the stuff
    count and one after every 4 bits of it, 6 with CRC 17 and 7 with CRC 21.

    Dynamic stuffing covers the 22 + 8n bits from SOF to the end of the data; its worst case, as in
    frame_bits, is one stuff bit per 4 bits after the first: ⌊(22 + 8n − 1)/4⌋, of which the 17-bit
    arbitration phase holds ⌊(17 − 1)/4⌋ = 4 (the one on the switch itself counted at the nominal rate)."""
    if n_bytes not in FD_LENGTHS:
        raise ValueError(f"CAN FD carries {', '.join(map(str, FD_LENGTHS))} data bytes, not {n_bytes}")
    crc, fixed_stuff = (17, 6) if n_bytes <= 16 else (21, 7)
    nominal, data = 17 + 13, 1 + 4 + 8 * n_bytes + 4 + crc + fixed_stuff
    if worst_case:
        arbitration_stuff = (17 - 1) // 4
        nominal += arbitration_stuff
        data += (22 + 8 * n_bytes - 1) // 4 - arbitration_stuff
    return nominal, data


class DriverError(HilctlError):
    """A driver's configuration is invalid, or the arm refused to come up."""


class MotorConfigMismatch(DriverError):
    """A motor's own configuration (mode, ranges, IDs, bit rate, watchdog) is not the profile's: the run is
    refused before any enable frame."""

    exit_code = 1


# The motors' own watchdog when driver.params.watchdog_s is not set: this many control periods.
WATCHDOG_PERIODS = 25


def watchdog_seconds(params: Mapping, period_s: float | None) -> float:
    """driver.params.watchdog_s, or WATCHDOG_PERIODS periods of the loop (0.1 s when the period is unknown)."""
    if "watchdog_s" not in params:
        return WATCHDOG_PERIODS * period_s if period_s else 0.1
    value = param_number("watchdog_s", params["watchdog_s"])
    if not 0.001 <= value <= 60:
        raise param_error("watchdog_s", params["watchdog_s"], "expected seconds in [0.001, 60]")
    return value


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


def params_mapping(params: Any, n_joints: Any, driver: str) -> Mapping:
    """The start of every driver's parse_params: a joint count of at least one, and a mapping."""
    if isinstance(n_joints, bool) or not isinstance(n_joints, int) or n_joints < 1:
        raise DriverError(f"{driver} driver needs at least one joint (got n_joints={n_joints!r})")
    params = {} if params is None else params
    if not isinstance(params, Mapping):
        raise DriverError(f"driver.params: expected a mapping (got {params!r})")
    return params


def finite_torques(tau: Any, n: int) -> np.ndarray:
    """Joint torques as n floats; a non-finite one is a SafetyFault: never put a guessed torque on the bus."""
    tau = np.asarray(tau, dtype=float)
    if tau.shape != (n,):
        raise ValueError(f"expected {n} joint torques, got shape {tau.shape}")
    if not np.all(np.isfinite(tau)):
        bad = [int(j) + 1 for j in np.flatnonzero(~np.isfinite(tau))]
        raise SafetyFault(f"non-finite torque command for joint(s) {bad}")
    return tau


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
    bus_voltage: float | None = None  # V, where the protocol reports it


@dataclass
class CycleFrames:
    """What one control cycle puts on the bus and what it expects back."""

    frames: list[can.Message]
    expected: int  # replies to wait for


class Transport(Protocol):
    """The I/O a driver may use during bring-up and shut-down (see hilctl.plants.can.CanTransport)."""

    def send(self, frames: list[can.Message]) -> None: ...

    def collect(self, driver: Driver, expected: int, timeout_s: float) -> dict[int, JointState]: ...

    def send_periodic(self, msg: can.Message, period_s: float):
        """A frame sent every period_s by the interface (a heartbeat); returns a task with stop()."""


class Driver(abc.ABC):
    """Host side of one arm's protocol. `params` is the profile's `driver.params` mapping."""

    name: ClassVar[str]
    # The bit rate the motors must be set to (a CAN FD bus: its data phase's), whether the bus is FD, and
    # the control period: set by hilctl before bring-up (None: unknown), for the configuration lock and the
    # default watchdog.
    bus_bitrate: int | None = None
    bus_fd: bool = False
    period_s: float | None = None

    def __init__(self, params: dict[str, Any], n_joints: int):
        self.params, self.n = params, n_joints
        self.motors: list[dict] | None = None  # each joint's configuration as configure() read it back

    @abc.abstractmethod
    def cycle(self, tau: np.ndarray) -> CycleFrames:
        """This cycle's frames commanding joint torques tau (N·m), already shaped and limited."""

    @abc.abstractmethod
    def decode(self, msg: can.Message) -> tuple[int, JointState] | None:
        """(joint index, state) for a reply of this arm, None for a frame that is not this arm's
        feedback; raises DecodeError for a frame on the arm's reply IDs that cannot be read."""

    def joint_of(self, msg: can.Message) -> int | None:
        """The joint a frame from the arm comes from, any frame of its (a cycle's reply, a register or SDO
        answer, a heartbeat), None when it is no joint's: what the emulated arm's injected reply faults
        act on. This default knows the cycle's replies only."""
        try:
            decoded = self.decode(msg)
        except DecodeError:
            return None
        return None if decoded is None else decoded[0]

    @abc.abstractmethod
    def reply_filters(self) -> list[dict]:
        """python-can filters ({"can_id", "can_mask", "extended"}) that pass this arm's replies."""

    @abc.abstractmethod
    def bits_per_cycle(self) -> int:
        """Bus bits one cycle costs, both directions, with worst-case bit stuffing."""

    def periodic_frames(self) -> list[tuple[int, float]]:
        """Classic frames the interface sends on the driver's behalf beside the cycle (e.g. a heartbeat):
        (data bytes, period in s) each, for the bus load. Valid once period_s is set."""
        return []

    def frame_sizes(self) -> list[int] | None:
        """Data bytes of each frame one cycle puts on the bus, both directions (for the CAN FD bus load,
        where a frame's time is not a sum of bits at one rate). None: the driver does not say."""
        return None

    @abc.abstractmethod
    def bring_up(self, transport: Transport) -> dict[int, JointState]:
        """Configure and enable torque with zero command; return each joint's state. Raises DriverError."""

    @abc.abstractmethod
    def shut_down(self, transport: Transport) -> None:
        """Command zero torque, then disable every motor. Must not raise: it runs on every stop."""

    def probe(self, transport: Transport) -> dict[int, JointState]:
        """Each joint's state without enabling torque (for the preflight). Default: nothing known."""
        return {}

    def configure(self, transport: Transport, strict: bool = True) -> list[dict]:
        """Before any enable frame: set the motors' own watchdogs, read back what each motor says of
        itself, and compare it with the profile: MotorConfigMismatch on a difference, or (strict False)
        the differences in self.mismatches, one list per joint. Returns one mapping per joint (also kept
        in self.motors). Default: nothing to set or read."""
        self.motors, self.mismatches = [{} for _ in range(self.n)], [[] for _ in range(self.n)]
        return self.motors

    def persist(self, transport: Transport) -> None:
        """Store what configure() set in the motors' non-volatile memory (flash has limited write cycles:
        only when the user asks). Default: the driver cannot."""
        raise DriverError(f"the {self.name} driver cannot store the motors' configuration")


class Device(abc.ABC):
    """Device side of the protocol, for the emulator: frames in, reply frames out."""

    name: ClassVar[str]

    def __init__(self, params: dict[str, Any], n_joints: int):
        self.params, self.n = params, n_joints

    def set_factory(self, motor_config: Mapping[str, Any], bus_bitrate: int) -> None:
        """The emulated motors' own configuration as they leave the factory (emulator.motor_config, the
        `motors` record's field names, one value or one per joint). Default: nothing configurable."""
        if motor_config:
            raise DriverError(f"emulator.motor_config: the emulated {self.name} motors have no configuration "
                              f"to set (got {', '.join(motor_config)})")

    @abc.abstractmethod
    def handle(self, msg: can.Message, arm: EmulatedArm) -> list[can.Message]:
        """Apply one received frame to the emulated arm and return the replies the hardware would send."""

    def handle_burst(self, msgs: list[can.Message], arm: EmulatedArm) -> list[can.Message] | None:
        """The frames that arrived together, answered at once where that comes out exactly as `handle`
        frame by frame would (a device's fast form of its common case); None: handle them one by one.
        Default: None."""
        return None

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

    def feed_watchdog(self, joint: int) -> None:
        """The motor heard the host: its own watchdog starts over."""

    def set_watchdog(self, joint: int, seconds: float | None) -> None:
        """The motor's own watchdog as the host set it (None: none)."""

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
