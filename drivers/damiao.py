"""Damiao DM-J register access: the motor's own configuration, its CAN-timeout watchdog, the lock that
compares what a motor says of itself with the profile.

The register protocol (the vendor's SDK, cross-checked with damiao-motor and openarm_can): requests go
to arbitration ID 0x7FF as 8 bytes [ESC_ID low, ESC_ID high, command, RID, d0, d1, d2, d3]; the command is
0x33 read, 0x55 write (d0..d3 the value), 0xAA store every register to flash (RID byte 0x01). The motor
answers a read or a write on its MST_ID with the same layout: [ESC_ID low, ESC_ID high, 0x33 or 0x55,
RID, value]. Values are little-endian: uint32 for RIDs 7–10, 13–16 and 35–36, float32 for the others.

Writes go to RAM and are lost at power-off unless stored; flash has limited write cycles, so hilctl
stores only when asked (`hilctl motors --persist`).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can

from hilctl.driver import DriverError

REGISTER_ID = 0x7FF
READ, WRITE, STORE, REFRESH = 0x33, 0x55, 0xAA, 0xCC

# The registers the configuration lock reads (RID → name), and the ones holding uint32 values.
MST_ID, ESC_ID, TIMEOUT, CTRL_MODE, SW_VER, PMAX, VMAX, TMAX, CAN_BR = 7, 8, 9, 10, 14, 21, 22, 23, 35
NAMES = {MST_ID: "MST_ID", ESC_ID: "ESC_ID", TIMEOUT: "TIMEOUT", CTRL_MODE: "CTRL_MODE", SW_VER: "sw_ver",
         PMAX: "PMAX", VMAX: "VMAX", TMAX: "TMAX", CAN_BR: "can_br"}
_UINT32 = frozenset((7, 8, 9, 10, 13, 14, 15, 16, 35, 36))
TIMEOUT_UNIT_S = 50e-6
MODE_MIT = 1
MODES = {1: "MIT", 2: "POS_VEL", 3: "VEL", 4: "POS_FORCE"}
# can_br codes (bit/s): 0-4 a classic CAN bus at that rate; 5-11 a CAN FD bus, the code naming its data
# phase's rate (the arbitration phase at the nominal rate). A code set over the bus takes effect once the
# motor is stored and powered again. Codes 0-9 are those OpenArm's bit-rate tool writes (its list of rates,
# indexed); 10 and 11 extend the FD range to 10 Mbit/s and are not confirmed by a second source.
BITRATES = {0: 125_000, 1: 200_000, 2: 250_000, 3: 500_000, 4: 1_000_000, 5: 2_000_000, 6: 2_500_000,
            7: 3_200_000, 8: 4_000_000, 9: 5_000_000, 10: 8_000_000, 11: 10_000_000}
FD_CODES = frozenset(range(5, 12))

# The configuration a motor reports, by field (the `motors` record's and emulator.motor_config's names).
FIELDS = {"ctrl_mode": CTRL_MODE, "p_max": PMAX, "v_max": VMAX, "t_max": TMAX, "mst_id": MST_ID,
          "esc_id": ESC_ID, "can_br": CAN_BR, "firmware": SW_VER, "timeout_s": TIMEOUT}


def is_uint32(rid: int) -> bool:
    return rid in _UINT32


def encode_value(rid: int, value: float) -> bytes:
    return struct.pack("<I", int(value)) if is_uint32(rid) else struct.pack("<f", float(value))


def decode_value(rid: int, data: bytes) -> float | int:
    return struct.unpack("<I" if is_uint32(rid) else "<f", data)[0]


def request(command_id: int, command: int, rid: int, value: bytes = b"\0\0\0\0") -> can.Message:
    data = bytes((command_id & 0xFF, command_id >> 8 & 0xFF, command, rid)) + value
    return can.Message(arbitration_id=REGISTER_ID, data=data, is_extended_id=False, dlc=8)


def read_request(command_id: int, rid: int) -> can.Message:
    return request(command_id, READ, rid)


def write_request(command_id: int, rid: int, value: float) -> can.Message:
    return request(command_id, WRITE, rid, encode_value(rid, value))


def store_request(command_id: int) -> can.Message:
    return request(command_id, STORE, 0x01)


def parse_reply(data: bytes) -> tuple[int, int, int, float | int] | None:
    """(ESC_ID, command, RID, value) of a register reply, None for anything else (a status reply)."""
    if len(data) != 8 or data[2] not in (READ, WRITE) or data[1] > 0x07:
        return None
    return data[0] | data[1] << 8, data[2], data[3], decode_value(data[3], bytes(data[4:8]))


def timeout_units(seconds: float) -> int:
    """TIMEOUT's value for a watchdog of `seconds` (50 µs units, rounded up: never shorter than asked)."""
    return math.ceil(seconds / TIMEOUT_UNIT_S - 1e-9)


def bitrate_mismatch(can_br: int, bus_bitrate: int | None, fd: bool = False) -> str | None:
    """Why a motor's can_br (RID 35) does not fit the profile's bus, or None when it does. The one place
    the bit rate is compared. bus_bitrate: the rate the motor's code must name, the data phase's on CAN FD
    (bus.data_bitrate), else the bus's (bus.bitrate)."""
    if bus_bitrate is None:
        return None
    code = int(can_br)
    key = "bus.data_bitrate" if fd else "bus.bitrate"
    rate = BITRATES.get(code)
    if rate is None:
        return f"code {code}, no Damiao bit rate (the profile's {key} is {bus_bitrate})"
    if (code in FD_CODES) != fd:
        motor = f"CAN FD at a data rate of {rate}" if code in FD_CODES else f"classic CAN at {rate}"
        bus = "a CAN FD bus (bus.fd true" if fd else "a classic CAN bus (bus.fd false"
        return f"{motor} bit/s (code {code}): the profile's is {bus}, {key} {bus_bitrate})"
    if rate != bus_bitrate:
        return f"{rate} bit/s (code {code}), the profile's {key} is {bus_bitrate}"
    return None


@dataclass(frozen=True)
class Expected:
    """What the profile says one motor must be."""

    esc_id: int
    mst_id: int
    p_max: float
    v_max: float
    t_max: float
    timeout_s: float


def motor_config(raw: Mapping[int, float | int]) -> dict[str, Any]:
    """A motor's registers as the `motors` record's fields."""
    out: dict[str, Any] = {}
    for name, rid in FIELDS.items():
        if rid not in raw:
            continue
        value = raw[rid]
        if name == "timeout_s":
            value = value * TIMEOUT_UNIT_S
        elif name == "can_br":
            out["can_bitrate"] = BITRATES.get(int(value))
        elif rid not in _UINT32:
            value = float(struct.unpack("<f", struct.pack("<f", value))[0])
        out[name] = value
    return out


def _same_float(motor: float, profile: float) -> bool:
    """The motor holds float32: the profile's value, rounded to float32, is what a match reads back."""
    return motor == struct.unpack("<f", struct.pack("<f", profile))[0]


def mismatches(j: int, raw: Mapping[int, float | int], want: Expected, bus_bitrate: int | None,
               fd: bool = False) -> list[str]:
    """One line per register where the motor and the profile disagree, each naming joint, register,
    the motor's value and the profile's."""
    who = f"joint {j + 1} (ESC_ID 0x{want.esc_id:03X})"
    out = []
    mode = raw.get(CTRL_MODE)
    if mode is not None and mode != MODE_MIT:
        out.append(f"{who}: register 10 (CTRL_MODE) is {mode} ({MODES.get(int(mode), 'unknown')}) on the motor, "
                   f"the profile drives it in MIT mode (1)")
    for rid, key, value in ((PMAX, "p_max", want.p_max), (VMAX, "v_max", want.v_max), (TMAX, "t_max", want.t_max)):
        got = raw.get(rid)
        if got is not None and not _same_float(float(got), value):
            out.append(f"{who}: register {rid} ({NAMES[rid]}) is {float(got):g} on the motor, the profile's "
                       f"driver.params.{key} is {value:g}")
    for rid, key, value in ((MST_ID, "reply_ids", want.mst_id), (ESC_ID, "command_ids", want.esc_id)):
        got = raw.get(rid)
        if got is not None and got != value:
            out.append(f"{who}: register {rid} ({NAMES[rid]}) is 0x{int(got):03X} on the motor, the profile's "
                       f"driver.params.{key} says 0x{value:03X}")
    if CAN_BR in raw:
        why = bitrate_mismatch(int(raw[CAN_BR]), bus_bitrate, fd)
        if why:
            out.append(f"{who}: register 35 (can_br) is {why}")
    got = raw.get(TIMEOUT)
    if got is not None and got != timeout_units(want.timeout_s):
        out.append(f"{who}: register 9 (TIMEOUT) reads {int(got)} ({int(got) * TIMEOUT_UNIT_S * 1e3:g} ms) after "
                   f"writing {timeout_units(want.timeout_s)} (driver.params.watchdog_s {want.timeout_s:g} s): the "
                   f"motor does not take its watchdog")
    return out


@dataclass(frozen=True)
class RegisterValue:
    value: float | int
    fault: None = None  # what the transport's collect looks at in a joint's reply


class RegisterReplies:
    """A decoder for the transport's collect: register replies of one RID on each joint's MST_ID."""

    def __init__(self, reply_ids: Sequence[int], command_ids: Sequence[int], rid: int):
        self._joint = {rid_: j for j, rid_ in enumerate(reply_ids)}
        self.command_ids, self.rid = command_ids, rid

    def decode(self, msg: can.Message) -> tuple[int, RegisterValue] | None:
        j = self._joint.get(msg.arbitration_id)
        if j is None or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        parsed = parse_reply(bytes(msg.data))
        if parsed is None or parsed[0] != self.command_ids[j] or parsed[2] != self.rid:
            return None
        return j, RegisterValue(parsed[3])


# ----------------------------------------------------------------------------- the emulated motor


class RegisterBank:
    """The registers of the emulated motors, factory-set from the profile (emulator.motor_config, per
    joint, the `motors` record's field names; unset fields follow driver.params and the bus)."""

    def __init__(self, command_ids: Sequence[int], reply_ids: Sequence[int], ranges: Sequence, bitrate: int,
                 overrides: Mapping[str, Any] | None = None):
        n = len(command_ids)
        code = {rate: c for c, rate in BITRATES.items()}.get(bitrate, 4)
        self.regs: list[dict[int, float | int]] = [
            {CTRL_MODE: MODE_MIT, PMAX: r.p_max, VMAX: r.v_max, TMAX: r.t_max, MST_ID: reply_ids[j],
             ESC_ID: command_ids[j], CAN_BR: code, SW_VER: 0x5012, TIMEOUT: 0} for j, r in enumerate(ranges)]
        self.stores = 0  # flash writes (0xAA)
        for key, value in (overrides or {}).items():
            if key == "can_bitrate":
                key, value = "can_br", _per_joint_codes(value, n)
            if key not in FIELDS:
                known = ", ".join(sorted([*FIELDS, "can_bitrate"]))
                raise DriverError(f"emulator.motor_config.{key}: no such field of a Damiao motor (known: {known})")
            values = value if isinstance(value, (list, tuple)) else [value] * n
            if len(values) != n:
                raise DriverError(f"emulator.motor_config.{key}: expected one value or a list of {n} (got {value!r})")
            for j, v in enumerate(values):
                if key == "timeout_s":
                    v = timeout_units(float(v))
                self.regs[j][FIELDS[key]] = int(v) if is_uint32(FIELDS[key]) else float(v)

    def value(self, j: int, rid: int) -> float | int:
        return self.regs[j][rid]


def _per_joint_codes(value: Any, n: int) -> Any:
    code = {rate: c for c, rate in BITRATES.items()}
    values = value if isinstance(value, (list, tuple)) else [value] * n
    bad = [v for v in values if v not in code]
    if bad:
        raise DriverError(f"emulator.motor_config.can_bitrate: {bad[0]!r} is no Damiao bit rate "
                          f"({', '.join(map(str, code))})")
    return [code[v] for v in values]
