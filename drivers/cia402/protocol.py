"""CiA 301 / CiA 402 protocol facts and the cycle's frame codec (pure: no I/O)."""

from __future__ import annotations

import logging
import math
import struct

import can
from canopen.emcy import EmcyError
from canopen.profiles.p402 import OperationMode, State402
from hilctl_drivers.common import frame

from hilctl.driver import (
    DecodeError,
)

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------ protocol facts

# CiA 301 predefined connection set (§2.1).
NMT_ID, SYNC_ID = 0x000, 0x080
EMCY_BASE, TPDO1_BASE, RPDO1_BASE, TPDO2_BASE, SDO_TX_BASE, SDO_RX_BASE, HEARTBEAT_BASE = (
    0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
PDO_INVALID, PDO_NO_RTR = 1 << 31, 1 << 30
TRANSMISSION_SYNC = 1  # synchronous, every SYNC

# CiA 402 objects (§2.2).
ERROR_CODE, CONTROLWORD, STATUSWORD = 0x603F, 0x6040, 0x6041
MODES_OF_OPERATION, MODES_OF_OPERATION_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, VELOCITY_ACTUAL = 0x6064, 0x606C
TARGET_TORQUE, MAX_TORQUE, TORQUE_DEMAND, RATED_TORQUE, TORQUE_ACTUAL = 0x6071, 0x6072, 0x6074, 0x6076, 0x6077
INTERPOLATION_PERIOD, SUPPORTED_DRIVE_MODES = 0x60C2, 0x6502
# How far 0x60C2 may be from the cycle period: what any period gets where the index is free (a value of
# at least 26 rounds by at most 0.5/25.5); a drive with a fixed index that cannot come as near is refused.
INTERPOLATION_TOLERANCE = 0.02
# SDO abort codes (CiA 301): an object or a sub-index the drive does not have; a write to a read-only one.
OBJECT_MISSING, SUBINDEX_MISSING, READ_ONLY = 0x06020000, 0x06090011, 0x06010002
MODE_CST, CST_SUPPORTED_BIT = OperationMode.CYCLIC_SYNCHRONOUS_TORQUE, 1 << 9

# Controlword commands (§2.3).
CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION = 0x00, 0x02, 0x06, 0x07, 0x0F
CW_FAULT_RESET = 0x80  # acts on the rising edge of bit 7
CW_DISABLE_OPERATION = CW_SWITCH_ON

# Power states by statusword: canopen's own table, State402.SW_MASK (name → (mask, value)).
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON = ("NOT READY TO SWITCH ON", "SWITCH ON DISABLED",
                                                     "READY TO SWITCH ON", "SWITCHED ON")
OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE, FAULT = ("OPERATION ENABLED", "QUICK STOP ACTIVE",
                                                                      "FAULT REACTION ACTIVE", "FAULT")
UNKNOWN = "UNKNOWN"
if {NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE,
        FAULT} != set(State402.SW_MASK):
    raise ImportError("canopen's State402.SW_MASK names other CiA 402 states than this driver knows")
SW_FAULT_BIT = 0x0008

# A few EMCY error codes by name; the CiA 301 classes are canopen's (EmcyError.DESCRIPTIONS).
_EMCY_CODES = {
    0x2310: "continuous over-current", 0x3210: "DC link over-voltage", 0x3220: "DC link under-voltage",
    0x4310: "drive over-temperature", 0x7305: "incremental encoder fault", 0x8130: "life guard / heartbeat error",
    0x8210: "PDO not processed due to length error", 0x8611: "following error",
}
I16_MIN, I16_MAX = -(1 << 15), (1 << 15) - 1
I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1

_RPDO1 = struct.Struct("<Hh")  # controlword, target torque
_TPDO1 = struct.Struct("<Hlh")  # statusword, position actual, torque actual
_TPDO2 = struct.Struct("<l")  # velocity actual
_EMCY = struct.Struct("<HB")

# The process image bring_up maps: (index, subindex, bits).
RPDO1_MAP = ((CONTROLWORD, 0, 16), (TARGET_TORQUE, 0, 16))
TPDO1_MAP = ((STATUSWORD, 0, 16), (POSITION_ACTUAL, 0, 32), (TORQUE_ACTUAL, 0, 16))
TPDO2_MAP = ((VELOCITY_ACTUAL, 0, 32),)

# Bring-up pacing: one exchange waits at most this long for the TPDOs of its SYNC.
EXCHANGE_TIMEOUT_S = 0.05
# Exchanges outside the cycle are at least this far apart, whatever the transport's collect does.
MIN_EXCHANGE_PERIOD_S = 0.001
# Whole state-machine walk: 3 transitions + a fault reset (3 exchanges) + margin, in step timeouts.
WALK_LIMIT_STEPS = 10


def state_of(statusword: int | None) -> str:
    """The CiA 402 power state a statusword reports."""
    if statusword is None:
        return UNKNOWN
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return UNKNOWN


def emcy_text(code: int) -> str:
    name = _EMCY_CODES.get(code)
    if name is not None:
        return name
    return EmcyError(code, 0, b"", 0.0).get_desc().lower() or "unknown error class"


# ---------------------------------------------------------------------------------------------- codec


def torque_to_permille(tau_drive_nm: float, rated_torque_mnm: int, max_permille: int) -> int:
    """Target torque in ‰ of the rated torque: round(τ / rated × 1000), clamped to ±max_permille and to
    I16. Clamping happens before rounding and conversion, so nothing ever wraps."""
    if not math.isfinite(tau_drive_nm):
        raise ValueError(f"cannot encode a non-finite torque ({tau_drive_nm!r})")
    permille = tau_drive_nm / (rated_torque_mnm / 1000.0) * 1000.0
    limit = min(max_permille, I16_MAX)
    permille = min(max(permille, -limit), limit)
    return min(max(round(permille), I16_MIN), I16_MAX)


def interpolation_period(period_s: float, index: int | None = None) -> tuple[int, int]:
    """0x60C2 for a cycle period: (value U8, index I8) with value·10^index s nearest period_s. Of equally
    near ones the largest index: 1 ms is (1, −3), not (10, −4); 2.5 ms is (25, −4). A period that no
    U8·10^index holds exactly (1/300 s) gets the nearest: (33, −4), 1 % short. `index`: a drive's fixed
    index (often −3, milliseconds), for which only the value is chosen."""
    if not math.isfinite(period_s) or period_s <= 0:
        raise ValueError(f"interpolation period {period_s!r} s: must be a positive number")
    best: tuple[float, int, int] | None = None
    for i in range(2, -10, -1) if index is None else (index,):  # 100 s down to 1 ns
        value = math.floor(period_s / 10.0 ** i + 0.5)
        if 1 <= value <= 255:
            error = interpolation_error(period_s, value, i)
            if best is None or error < best[0]:
                best = (error, value, i)
    if best is None:
        held = "1 ns to 25.5 ks" if index is None else f"1 to 255 × 10^{index} s"
        raise ValueError(f"interpolation period {period_s!r} s: outside what 0x60C2 holds ({held})")
    return best[1], best[2]


def interpolation_error(period_s: float, value: int, index: int) -> float:
    """How far value·10^index s is from period_s, relative (0 where only the float's last digits differ)."""
    error = abs(value * 10.0 ** index - period_s) / period_s
    return 0.0 if error < 1e-9 else error


def pack_rpdo1(controlword: int, target_torque_permille: int) -> bytes:
    return _RPDO1.pack(controlword & 0xFFFF, min(max(target_torque_permille, I16_MIN), I16_MAX))


def unpack_tpdo1(data: bytes) -> tuple[int, int, int]:
    """(statusword, position actual, torque actual ‰) of an 8-byte TPDO1."""
    if len(data) != _TPDO1.size:
        raise DecodeError(f"TPDO1 has {len(data)} data bytes, expected {_TPDO1.size}")
    return _TPDO1.unpack(data)


def unpack_tpdo2(data: bytes) -> int:
    if len(data) != _TPDO2.size:
        raise DecodeError(f"TPDO2 has {len(data)} data bytes, expected {_TPDO2.size}")
    return _TPDO2.unpack(data)[0]


def unpack_emcy(data: bytes) -> tuple[int, int]:
    """(error code, error register). CiA 301 EMCY frames have 8 bytes; the 5 vendor bytes are not read,
    and a shorter frame is accepted as long as code and register are there (it still reports a fault)."""
    if len(data) < _EMCY.size:
        raise DecodeError(f"EMCY has {len(data)} data bytes, expected 8")
    return _EMCY.unpack_from(data)


def sync_frame() -> can.Message:
    return frame(SYNC_ID, b"")


def nmt_frame(command: int, node_id: int) -> can.Message:
    return frame(NMT_ID, bytes((command, node_id)))


def error_register(code: int) -> int:
    """The error register (0x1001) that goes with an EMCY error code: bit 0 generic, 1 current, 2 voltage,
    3 temperature, 4 communication (CiA 301)."""
    cls = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}.get(code >> 12, 0)
    if code & 0xFF00 == 0x8100 or code & 0xFF00 == 0x8200:
        cls = 0x10
    return 0x01 | cls
