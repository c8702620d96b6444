"""The MIT-mode frames: the command and reply codecs with the firmware's truncating float↔uint mapping,
the special frames, and the Damiao and AK status codes and fault names. Pure: no I/O."""

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hilctl.driver import DecodeError

# Special frames: FF×7 then the code, on the motor's command ID (§1.5).
SPECIAL_PREFIX = b"\xff" * 7
ENABLE, DISABLE, SET_ZERO, CLEAR_ERROR = 0xFC, 0xFD, 0xFE, 0xFB
# Damiao register/refresh channel (§1.6): [id_lo, id_hi, cmd, RID, d0..d3].
DAMIAO_REGISTER_ID, DAMIAO_REFRESH = 0x7FF, 0xCC

DAMIAO_STATUS = {
    0x0: "disabled", 0x1: "enabled", 0x8: "over-voltage", 0x9: "under-voltage", 0xA: "over-current",
    0xB: "MOS over-temperature", 0xC: "coil over-temperature", 0xD: "communication lost (CAN timeout)",
    0xE: "overload",
}
AK_ERRORS = {
    0: "none", 1: "over-temperature", 2: "over-current", 3: "over-voltage", 4: "under-voltage",
    5: "encoder fault", 6: "phase-current unbalance",
}

# Emulator: injected fault names (normalised: lower case, no separators) → codes. Unknown names map to
# the generic code (Damiao overload, AK over-current) so an injected fault is never silently dropped.
_DAMIAO_FAULT_CODES = {
    "overvoltage": 0x8, "undervoltage": 0x9, "overcurrent": 0xA, "overtemp": 0xB, "overtemperature": 0xB,
    "mosovertemp": 0xB, "coilovertemp": 0xC, "motorovertemp": 0xC, "rotorovertemp": 0xC, "commlost": 0xD,
    "communicationlost": 0xD, "cantimeout": 0xD, "timeout": 0xD, "overload": 0xE,
}
_AK_FAULT_CODES = {
    "overtemp": 1, "overtemperature": 1, "mosovertemp": 1, "coilovertemp": 1, "motorovertemp": 1,
    "overcurrent": 2, "overvoltage": 3, "undervoltage": 4, "encoder": 5, "encoderfault": 5,
    "phaseunbalance": 6, "phasecurrentunbalance": 6,
}
_DAMIAO_GENERIC_FAULT, _AK_GENERIC_FAULT = 0xE, 2
# The names `emulator.faults.motor_fault` may inject (normalised), checked before a rehearsal starts: a
# misspelt name would otherwise be injected as the generic fault and the rehearsal test something else.
INJECTABLE_FAULTS = frozenset(_DAMIAO_FAULT_CODES) | frozenset(_AK_FAULT_CODES)


# --------------------------------------------------------------------------------------------- codec


@dataclass(frozen=True)
class Ranges:
    """One motor's MIT scaling: p, v, t in ±max; kp in 0..kp_max, kd in 0..kd_max."""

    p_max: float
    v_max: float
    t_max: float
    kp_max: float = 500.0
    kd_max: float = 5.0


DM_J4310 = Ranges(12.5, 30.0, 10.0)
BUS_VOLTAGE_MAX = 40.0  # V: the 7-byte reply's last byte spans 0..40 V in 8 bits


@dataclass(frozen=True)
class Reply:
    motor_id: int  # damiao: ID[3:0] only; classic: data[0]
    p: float
    v: float
    tau: float
    code: int  # damiao: status nibble; classic: AK error byte (0 on 6- and 7-byte replies)
    temperatures: tuple[float, ...]
    bus_voltage: float | None = None  # classic 7-byte replies (Mini Cheetah firmware), V


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Clamp, then truncate like the firmware (bgkatz math_ops.c): never wraps, never rounds."""
    if math.isnan(x):
        raise ValueError("cannot encode NaN")
    top = (1 << bits) - 1
    if x >= hi:  # the ends exactly: (hi − lo)·top/(hi − lo) can come out a hair under top in float64
        return top
    if x <= lo:
        return 0
    u = int((x - lo) * top / (hi - lo))
    return min(max(u, 0), top)


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(p: float, v: float, kp: float, kd: float, t: float, ranges: Ranges) -> bytes:
    """Classic MIT order, big-endian bit packing: P16 V12 KP12 KD12 T12."""
    r = ranges
    pi = float_to_uint(p, -r.p_max, r.p_max, 16)
    vi = float_to_uint(v, -r.v_max, r.v_max, 12)
    kpi = float_to_uint(kp, 0.0, r.kp_max, 12)
    kdi = float_to_uint(kd, 0.0, r.kd_max, 12)
    ti = float_to_uint(t, -r.t_max, r.t_max, 12)
    return bytes((pi >> 8, pi & 0xFF, vi >> 4, (vi & 0xF) << 4 | kpi >> 8, kpi & 0xFF,
                  kdi >> 4, (kdi & 0xF) << 4 | ti >> 8, ti & 0xFF))


def torque_command_head(ranges: Ranges) -> bytes:
    """The first 7 bytes of pack_command(0, 0, 0, 0, t, ranges) but for T's top nibble (byte 6's low
    bits): for a pure torque command they do not depend on t (torque_command)."""
    zero = pack_command(0.0, 0.0, 0.0, 0.0, 0.0, ranges)
    return zero[:6] + bytes((zero[6] & 0xF0,))


def torque_command(head: bytes, t: float, ranges: Ranges) -> bytes:
    """pack_command(0, 0, 0, 0, t, ranges), given torque_command_head(ranges): a cycle's commands encode
    one number each."""
    ti = float_to_uint(t, -ranges.t_max, ranges.t_max, 12)
    return head[:6] + bytes((head[6] | ti >> 8, ti & 0xFF))


def unpack_command(data: bytes, ranges: Ranges) -> tuple[float, float, float, float, float]:
    """(p, v, kp, kd, t) of an 8-byte command frame."""
    if len(data) != 8:
        raise DecodeError(f"MIT command has {len(data)} data bytes, expected 8")
    r = ranges
    pi = data[0] << 8 | data[1]
    vi = data[2] << 4 | data[3] >> 4
    kpi = (data[3] & 0xF) << 8 | data[4]
    kdi = data[5] << 4 | data[6] >> 4
    ti = (data[6] & 0xF) << 8 | data[7]
    return (uint_to_float(pi, -r.p_max, r.p_max, 16), uint_to_float(vi, -r.v_max, r.v_max, 12),
            uint_to_float(kpi, 0.0, r.kp_max, 12), uint_to_float(kdi, 0.0, r.kd_max, 12),
            uint_to_float(ti, -r.t_max, r.t_max, 12))


def _pack_pvt(p: float, v: float, tau: float, r: Ranges) -> bytes:
    pi = float_to_uint(p, -r.p_max, r.p_max, 16)
    vi = float_to_uint(v, -r.v_max, r.v_max, 12)
    ti = float_to_uint(tau, -r.t_max, r.t_max, 12)
    return bytes((pi >> 8, pi & 0xFF, vi >> 4, (vi & 0xF) << 4 | ti >> 8, ti & 0xFF))


def _byte(x: float) -> int:
    return min(max(int(x), 0), 255)


def pack_reply(motor_id: int, p: float, v: float, tau: float, ranges: Ranges, variant: str, *,
               code: int = 0, temperatures: Sequence[float] = (), dlc: int = 8, bus_voltage: float = 24.0) -> bytes:
    """A reply frame's data. damiao: code = status nibble, temperatures = (T_MOS, T_rotor); classic:
    code = AK error byte and temperatures = (T,) on 8 bytes, neither on 6."""
    temps = [_byte(t) for t in temperatures]
    if variant == "damiao":
        temps = (temps + [0, 0])[:2]
        return bytes(((code & 0xF) << 4 | motor_id & 0xF,)) + _pack_pvt(p, v, tau, ranges) + bytes(temps)
    if variant != "classic":
        raise ValueError(f"unknown MIT variant {variant!r}")
    body = bytes((motor_id & 0xFF,)) + _pack_pvt(p, v, tau, ranges)
    if dlc == 6:
        return body
    if dlc == 7:
        return body + bytes((min(max(round(bus_voltage / BUS_VOLTAGE_MAX * 255), 0), 255),))
    if dlc != 8:
        raise ValueError(f"classic MIT replies have 6, 7 or 8 data bytes, not {dlc}")
    return body + bytes(((temps + [0])[0], code & 0xFF))


def unpack_reply(data: bytes, ranges: Ranges, variant: str) -> Reply:
    allowed = (8,) if variant == "damiao" else (6, 7, 8)
    if len(data) not in allowed:
        raise DecodeError(f"{variant} MIT reply has {len(data)} data bytes, expected {' or '.join(map(str, allowed))}")
    r = ranges
    p = uint_to_float(data[1] << 8 | data[2], -r.p_max, r.p_max, 16)
    v = uint_to_float(data[3] << 4 | data[4] >> 4, -r.v_max, r.v_max, 12)
    tau = uint_to_float((data[4] & 0xF) << 8 | data[5], -r.t_max, r.t_max, 12)
    if variant == "damiao":
        return Reply(data[0] & 0xF, p, v, tau, data[0] >> 4, (float(data[6]), float(data[7])))
    if len(data) == 6:
        return Reply(data[0], p, v, tau, 0, ())
    if len(data) == 7:
        return Reply(data[0], p, v, tau, 0, (), data[6] * BUS_VOLTAGE_MAX / 255)
    return Reply(data[0], p, v, tau, data[7], (float(data[6]),))


def special_frame(code: int) -> bytes:
    return SPECIAL_PREFIX + bytes((code,))


def refresh_request(command_id: int) -> bytes:
    """Damiao status refresh on 0x7FF: answered with a normal reply, changes nothing."""
    return bytes((command_id & 0xFF, command_id >> 8, DAMIAO_REFRESH, 0, 0, 0, 0, 0))


def damiao_fault(code: int) -> str | None:
    """Fault text of a Damiao status nibble; None for disabled/enabled. Undefined codes are faults."""
    if code in (0x0, 0x1):
        return None
    return DAMIAO_STATUS.get(code, f"unknown status 0x{code:X}")


def ak_fault(code: int) -> str | None:
    if code == 0:
        return None
    return AK_ERRORS.get(code, f"unknown error code {code}")
