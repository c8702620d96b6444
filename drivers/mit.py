"""MIT-mode actuators (Damiao DM-J, CubeMars AK V1/V2, Mini Cheetah) driven in pure torque mode.

Protocol facts are from the reference notes, docs/can-protocols.md §1 (frame layouts, truncating
float↔uint mapping, special frames, IDs) and §3 (bus arithmetic). Two reply variants:

- ``damiao``: 8-byte replies on a per-motor MST_ID, data[0] = ERR nibble (high) | ID[3:0] (low),
  then pos16, vel12, tau12, T_MOS, T_rotor. Routed by arbitration ID.
- ``classic``: replies on the host's master ID with the motor ID in data[0], then pos16, vel12,
  tau12 and, on 8-byte firmware, temperature and an error byte. Routed by data[0].

Sign and zero conventions: q_joint = direction·q_motor + offset, v and tau scale by direction.

driver.params (per-joint keys take one value for every joint or a list of n_joints):
  variant          "damiao" | "classic"                              required
  command_ids      list of n 11-bit IDs (classic: ≤ 0xFF, sent back in data[0])   required
  reply_ids        damiao only: list of n MST_IDs, ≠ 0, ≠ 0x7FF        required
  master_id        classic only: the host ID replies arrive on         default 0
  reply_dlc        classic only: 6 (Mini Cheetah), 7 (current Mini Cheetah firmware: + bus voltage,
                   8 bits over 0–40 V) or 8 (AK, + temperature, error)            default 8
  p_max, v_max, t_max   per joint, symmetric ±max ranges set in the motor   required
  kp_max, kd_max   per joint                                           default 500, 5
  direction        per joint, +1 or −1                                 default 1
  offset           per joint, rad                                      default 0
  reply_timeout_s  reply wait in bring-up, shut-down and probe          default 0.25
  watchdog_s       damiao: the motors' own CAN timeout (TIMEOUT, RID 9), set in RAM at bring-up
                   before any enable frame and read back         default 25 control periods

Bring-up (damiao) first reads each motor's configuration registers (drivers/damiao.py) and refuses the
run on any difference from the profile; classic firmware has no such registers, and the preflight says
so: its motors run with no watchdog hilctl can set.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
from hilctl_drivers import damiao

from hilctl.driver import (
    CycleFrames,
    DecodeError,
    Driver,
    DriverError,
    JointState,
    MotorConfigMismatch,
    Transport,
    finite_torques,
    frame_bits,
    param_error,
    param_number,
    param_per_joint,
    params_mapping,
    watchdog_seconds,
)

log = logging.getLogger(__name__)

VARIANTS = ("damiao", "classic")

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


def _frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data))


# ------------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class MitConfig:
    variant: str
    command_ids: tuple[int, ...]
    reply_ids: tuple[int, ...]  # damiao: MST_ID per joint; classic: (master_id,)
    reply_dlc: int
    ranges: tuple[Ranges, ...]
    direction: tuple[int, ...]
    offset: tuple[float, ...]
    reply_timeout_s: float


_COMMON_KEYS = {"variant", "command_ids", "p_max", "v_max", "t_max", "kp_max", "kd_max", "direction", "offset",
                "reply_timeout_s", "watchdog_s"}
_VARIANT_KEYS = {"damiao": {"reply_ids"}, "classic": {"master_id", "reply_dlc"}}


_bad, _number = param_error, param_number


def _per_joint(params: Mapping, key: str, n: int, default: float | None = None) -> list[float]:
    """One number for every joint, or a list of n; required when there is no default."""
    values = param_per_joint(params, key, n, default)
    if values is None:
        raise DriverError(f"driver.params.{key}: required (one value or a list of {n})")
    return values


def _can_id(key: str, value: Any, top: int = 0x7FF) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= top:
        raise _bad(key, value, f"expected an integer ID in 0..0x{top:X}")
    return value


def _id_list(params: Mapping, key: str, n: int, top: int) -> tuple[int, ...]:
    if key not in params:
        raise DriverError(f"driver.params.{key}: required (a list of {n} IDs)")
    value = params[key]
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise _bad(key, value, f"expected a list of {n} IDs, one per joint")
    ids = tuple(_can_id(key, x, top) for x in value)
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise _bad(key, list(value), f"duplicate ID(s) {', '.join(f'0x{i:03X}' for i in dup)}")
    return ids


def parse_params(params: Mapping[str, Any] | None, n_joints: int) -> MitConfig:
    """Validate the profile's driver.params; every error names the key and the bad value."""
    params = params_mapping(params, n_joints, "MIT")
    n = n_joints
    variant = params.get("variant")
    if variant not in VARIANTS:
        raise _bad("variant", variant, f"expected one of {', '.join(VARIANTS)}")
    # Unknown keys are errors: a misspelt `direction` silently defaulting to +1 would reverse a joint.
    for key in params:
        if key not in _COMMON_KEYS | _VARIANT_KEYS[variant]:
            allowed = ", ".join(sorted(_COMMON_KEYS | _VARIANT_KEYS[variant]))
            raise _bad(key, params[key], f"unknown key for variant {variant!r}; known keys: {allowed}")

    # Classic replies carry the motor ID in one byte (data[0]), so larger IDs could not be routed.
    command_ids = _id_list(params, "command_ids", n, 0x7FF if variant == "damiao" else 0xFF)
    if variant == "damiao":
        reply_ids = _id_list(params, "reply_ids", n, 0x7FF)
        if 0 in reply_ids:  # the vendor forbids it, and 0x000 is also the CANopen NMT COB-ID
            raise _bad("reply_ids", list(params["reply_ids"]), "MST_ID 0x000 is not allowed")
        if DAMIAO_REGISTER_ID in command_ids:
            raise _bad("command_ids", list(params["command_ids"]), "0x7FF is Damiao's register/refresh ID")
        if DAMIAO_REGISTER_ID in reply_ids:
            raise _bad("reply_ids", list(params["reply_ids"]), "0x7FF is Damiao's register/refresh ID")
        clash = sorted(set(reply_ids) & set(command_ids))
        if clash:
            raise _bad("reply_ids", list(params["reply_ids"]),
                       f"ID(s) {', '.join(f'0x{i:03X}' for i in clash)} are also command_ids")
        reply_dlc = 8
    else:
        master = _can_id("master_id", params.get("master_id", 0))
        if master in command_ids:
            raise _bad("master_id", master, "the host/master ID is also one of command_ids")
        reply_ids = (master,)
        reply_dlc = params.get("reply_dlc", 8)
        if reply_dlc not in (6, 7, 8) or isinstance(reply_dlc, bool):
            raise _bad("reply_dlc", reply_dlc, "expected 6 (Mini Cheetah), 7 (Mini Cheetah with bus voltage) or 8 "
                                               "(AK with temperature and error)")

    limits = {}
    for key, default in (("p_max", None), ("v_max", None), ("t_max", None), ("kp_max", 500.0), ("kd_max", 5.0)):
        # No defaults for p/v/t: a wrong torque scale silently multiplies every command.
        values = _per_joint(params, key, n, default)
        if any(x <= 0 for x in values):
            raise _bad(key, params[key], "expected values > 0")
        limits[key] = values
    ranges = tuple(Ranges(*(limits[k][j] for k in ("p_max", "v_max", "t_max", "kp_max", "kd_max")))
                   for j in range(n))
    direction = _per_joint(params, "direction", n, 1.0)
    if any(d not in (1.0, -1.0) for d in direction):
        raise _bad("direction", params["direction"], "expected +1 or -1 per joint")
    offset = _per_joint(params, "offset", n, 0.0)
    watchdog_seconds(params, None)  # a bad value is an error now, not at bring-up
    timeout = _number("reply_timeout_s", params.get("reply_timeout_s", 0.25))
    if not 0 < timeout <= 10:
        raise _bad("reply_timeout_s", params["reply_timeout_s"], "expected seconds in (0, 10]")
    return MitConfig(variant, command_ids, reply_ids, reply_dlc, ranges,
                     tuple(int(d) for d in direction), tuple(offset), timeout)


# ------------------------------------------------------------------------------------- host side


class _BringUpRefused(Exception):
    """Internal: some motors did not answer or did not come up; becomes a DriverError after disabling."""


class MitDriver(Driver):
    name = "mit"

    def __init__(self, params: dict[str, Any], n_joints: int):
        super().__init__(params, n_joints)
        self.config = c = parse_params(params, n_joints)
        self._joint_by_reply_id = {rid: j for j, rid in enumerate(c.reply_ids)} if c.variant == "damiao" else {}
        self._joint_by_motor_id = {cid: j for j, cid in enumerate(c.command_ids)}
        # True between a successful bring-up and shut-down: a Damiao motor that then reports "disabled"
        # (e.g. after a brown-out reset) applies no torque, so decode reports it as a fault.
        self._running = False

    # -- frames
    def _special(self, code: int) -> list[can.Message]:
        return [_frame(cid, special_frame(code)) for cid in self.config.command_ids]

    def enable_frames(self) -> list[can.Message]:
        return self._special(ENABLE)

    def disable_frames(self) -> list[can.Message]:
        return self._special(DISABLE)

    def set_zero_frames(self) -> list[can.Message]:
        """Not used by bring-up: setting zero writes flash and moves every q reading."""
        return self._special(SET_ZERO)

    def clear_error_frames(self) -> list[can.Message]:
        if self.config.variant != "damiao":
            # Classic firmware would read FF…FB as a command with kp, kd and p at full scale.
            raise DriverError("clear-error (FB) exists only for variant 'damiao'")
        return self._special(CLEAR_ERROR)

    def cycle(self, tau: np.ndarray) -> CycleFrames:
        tau = finite_torques(tau, self.n)  # last line of defence
        c = self.config
        # Pure torque: kp = kd = 0 makes p and v irrelevant; pack_command clamps t to ±t_max.
        frames = [_frame(c.command_ids[j], pack_command(0.0, 0.0, 0.0, 0.0, c.direction[j] * tau[j], c.ranges[j]))
                  for j in range(self.n)]
        return CycleFrames(frames, expected=self.n)

    # -- replies
    def decode(self, msg: can.Message) -> tuple[int, JointState] | None:
        if msg.is_extended_id or msg.is_error_frame:
            return None
        c, aid = self.config, msg.arbitration_id
        if c.variant == "damiao":
            j = self._joint_by_reply_id.get(aid)
            if j is None:
                return None
            reply = unpack_reply(self._payload(msg, 8), c.ranges[j], "damiao")
            if reply.motor_id != c.command_ids[j] & 0xF:
                # Catches swapped reply_ids, which would otherwise feed one joint's state to another.
                raise DecodeError(f"reply on 0x{aid:03X} carries ID nibble {reply.motor_id}, expected "
                                  f"{c.command_ids[j] & 0xF} for joint {j + 1}; check driver.params.reply_ids")
            fault = damiao_fault(reply.code)
            if fault is None and reply.code == 0x0 and self._running:
                fault = "disabled while running"
        else:
            if aid != c.reply_ids[0]:
                return None
            data = self._payload(msg, c.reply_dlc)
            j = self._joint_by_motor_id.get(data[0])
            if j is None:
                raise DecodeError(f"reply on master ID 0x{aid:03X} from unknown motor id {data[0]}")
            reply = unpack_reply(data, c.ranges[j], "classic")
            fault = ak_fault(reply.code)
        d = c.direction[j]
        return j, JointState(q=d * reply.p + c.offset[j], v=d * reply.v, tau=d * reply.tau, status=reply.code,
                             fault=fault, temperatures=reply.temperatures, bus_voltage=reply.bus_voltage)

    @staticmethod
    def _payload(msg: can.Message, dlc: int) -> bytes:
        if msg.is_remote_frame:
            raise DecodeError(f"remote frame on reply ID 0x{msg.arbitration_id:03X}")
        if len(msg.data) != dlc or msg.dlc != dlc:
            raise DecodeError(f"reply on 0x{msg.arbitration_id:03X} has DLC {msg.dlc}, expected {dlc}")
        return bytes(msg.data)

    def reply_filters(self) -> list[dict]:
        return [{"can_id": rid, "can_mask": 0x7FF, "extended": False} for rid in self.config.reply_ids]

    def bits_per_cycle(self) -> int:
        return self.n * (frame_bits(8) + frame_bits(self.config.reply_dlc))

    def frame_sizes(self) -> list[int]:
        return [8] * self.n + [self.config.reply_dlc] * self.n

    # -- the motors' own configuration
    NO_WATCHDOG = "none: classic MIT / CubeMars AK firmware has no CAN-timeout register hilctl can set"

    def configure(self, transport: Transport, strict: bool = True) -> list[dict]:
        """damiao: read the configuration registers, set TIMEOUT in RAM, read it back, compare everything
        with the profile (MotorConfigMismatch names each difference). classic: nothing to read."""
        c = self.config
        self.mismatches = [[] for _ in range(self.n)]
        if c.variant != "damiao":
            self.motors = [{"watchdog": self.NO_WATCHDOG} for _ in range(self.n)]
            return self.motors
        timeout_s = watchdog_seconds(self.params, self.period_s)
        raw: list[dict[int, float | int]] = [{} for _ in range(self.n)]
        for rid in (damiao.CTRL_MODE, damiao.PMAX, damiao.VMAX, damiao.TMAX, damiao.MST_ID, damiao.ESC_ID,
                    damiao.CAN_BR, damiao.SW_VER):
            self._registers(transport, rid, [damiao.read_request(cid, rid) for cid in c.command_ids], raw)
        units = damiao.timeout_units(timeout_s)
        self._registers(transport, damiao.TIMEOUT,
                        [damiao.write_request(cid, damiao.TIMEOUT, units) for cid in c.command_ids], raw)
        self._registers(transport, damiao.TIMEOUT, [damiao.read_request(cid, damiao.TIMEOUT) for cid in c.command_ids],
                        raw)
        for j in range(self.n):
            want = damiao.Expected(c.command_ids[j], c.reply_ids[j], c.ranges[j].p_max, c.ranges[j].v_max,
                                   c.ranges[j].t_max, timeout_s)
            self.mismatches[j] = damiao.mismatches(j, raw[j], want, self.bus_bitrate, self.bus_fd)
        problems = [line for joint in self.mismatches for line in joint]
        if problems and strict:
            raise MotorConfigMismatch("motor configuration differs from the profile: " + "; ".join(problems))
        self.motors = [damiao.motor_config(r) | {"watchdog": "TIMEOUT (RID 9), set in RAM"} for r in raw]
        return self.motors

    def persist(self, transport: Transport) -> None:
        """damiao: store every register to flash (0xAA), motors disabled; classic firmware has no store."""
        if self.config.variant != "damiao":
            raise DriverError("classic MIT firmware has no register store")
        transport.send([damiao.store_request(cid) for cid in self.config.command_ids])

    def _registers(self, transport: Transport, rid: int, frames: list[can.Message],
                   into: list[dict[int, float | int]]) -> None:
        """One register of every motor: the requests, then each motor's reply (a write's is its echo)."""
        c = self.config
        transport.send(frames)
        got = transport.collect(damiao.RegisterReplies(c.reply_ids, c.command_ids, rid), self.n, c.reply_timeout_s)
        silent = [j for j in range(self.n) if j not in got]
        if silent:
            raise DriverError("no answer to a register request (RID " + f"{rid} {damiao.NAMES.get(rid, '')})".strip()
                              + " from " + ", ".join(f"joint {j + 1} (ESC_ID 0x{c.command_ids[j]:03X})" for j in silent)
                              + "; are they powered and on this bus, Damiao firmware, and do their MST_IDs match "
                                "driver.params.reply_ids?")
        for j, reply in got.items():
            into[j][rid] = reply.value

    # -- I/O phases
    def bring_up(self, transport: Transport) -> dict[int, JointState]:
        if self.motors is None:  # the preflight has not done it: the watchdogs before any enable frame
            try:
                self.configure(transport)
            except MotorConfigMismatch:
                raise
            except DriverError as exc:
                raise DriverError(f"MIT bring-up failed: {exc}; no motor was enabled") from exc
            except Exception as exc:  # noqa: BLE001 - a transport's error, as one line
                raise DriverError(f"reading the motors' configuration failed ({type(exc).__name__}: {exc}); "
                                  f"no motor was enabled") from exc
        states: dict[int, JointState] = {}
        try:
            for phase, frames in (("enable", self.enable_frames()),
                                  ("zero-torque command", self.cycle(np.zeros(self.n)).frames)):
                transport.send(frames)
                states = transport.collect(self, self.n, self.config.reply_timeout_s)
                problems = self._problems(states)
                if problems:
                    raise _BringUpRefused(f"at {phase}: {'; '.join(problems)}")
        except BaseException as exc:  # anything after the first enable frame: leave no motor enabled
            disabled = self._disable_best_effort(transport)
            if not isinstance(exc, Exception):  # KeyboardInterrupt, SystemExit: propagate as they are
                raise
            detail = str(exc) if isinstance(exc, _BringUpRefused) else f"({type(exc).__name__}: {exc})"
            what = "disable was sent to every motor" if disabled else "SENDING DISABLE FAILED, check the motors"
            raise DriverError(f"MIT bring-up failed {detail}; {what}") from exc
        self._running = True
        return states

    def _problems(self, states: dict[int, JointState]) -> list[str]:
        out = []
        for j, cid in enumerate(self.config.command_ids):
            s = states.get(j)
            if s is None:
                out.append(f"joint {j + 1} (ID 0x{cid:03X}) did not answer")
            elif s.fault is not None:
                out.append(f"joint {j + 1} (ID 0x{cid:03X}) reports fault: {s.fault}")
            elif self.config.variant == "damiao" and s.status != 0x1:
                out.append(f"joint {j + 1} (ID 0x{cid:03X}) did not enable (status: disabled)")
        return out

    def _disable_best_effort(self, transport: Transport) -> bool:
        """Disable every motor; True when the frames were sent (replies are collected but not required)."""
        try:
            transport.send(self.disable_frames())
        except Exception:
            log.exception("MIT: sending disable to every motor failed")
            return False
        try:
            transport.collect(self, self.n, self.config.reply_timeout_s)
        except Exception:
            log.exception("MIT: collecting the replies to disable failed")
        return True

    def shut_down(self, transport: Transport) -> None:
        self._running = False
        timeout = self.config.reply_timeout_s
        try:
            try:
                transport.send(self.cycle(np.zeros(self.n)).frames)
                transport.collect(self, self.n, timeout)
            except Exception:
                log.exception("MIT shut-down: zero-torque command failed; disabling anyway")
        finally:  # disable even when the zero-torque step was interrupted
            try:
                transport.send(self.disable_frames())
                answered = transport.collect(self, self.n, timeout)
                silent = [j for j in range(self.n) if j not in answered]
                if silent:  # one retry for motors that did not confirm; CAN already retransmits on error
                    log.warning("MIT shut-down: joint(s) %s did not confirm disable; retrying",
                                [j + 1 for j in silent])
                    transport.send([self.disable_frames()[j] for j in silent])
                    transport.collect(self, len(silent), timeout)
            except Exception:
                log.exception("MIT shut-down: disabling the motors failed")

    def probe(self, transport: Transport) -> dict[int, JointState]:
        c = self.config
        if c.variant == "damiao":
            frames = [_frame(DAMIAO_REGISTER_ID, refresh_request(cid)) for cid in c.command_ids]
        else:  # FD is answered by every classic firmware and leaves the motor disabled
            frames = self.disable_frames()
        transport.send(frames)
        return transport.collect(self, self.n, c.reply_timeout_s)


# The emulated motors live in hilctl_drivers.mit_device (they import this module's codec).
def __getattr__(name: str):
    if name in ("DEVICE", "MitDevice"):
        from hilctl_drivers.mit_device import MitDevice

        return MitDevice
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


DRIVER = MitDriver
