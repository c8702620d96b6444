"""CANopen CiA 402 servo drives in Cyclic Synchronous Torque mode (CST, mode 10), one drive per joint.

Protocol facts are from the reference notes, can-protocols.md §2 (CiA 301 COB-IDs and PDO parameters,
CiA 402 objects, the power state machine, the `canopen` library and its pitfalls) and §3 (bus
arithmetic).

Process image per drive, configured by `bring_up` with transmission type 1 (every SYNC):

- RPDO1 0x200+node, 4 B: controlword 0x6040 U16 LE, target torque 0x6071 I16 LE (‰ of 0x6076)
- TPDO1 0x180+node, 8 B: statusword 0x6041 U16, position actual 0x6064 I32 (increments),
  torque actual 0x6077 I16 (‰ of 0x6076)
- TPDO2 0x280+node, 4 B, only with ``velocity_pdo: true``: velocity actual 0x606C I32

A cycle is one RPDO1 per drive, then one SYNC (0x080, 0 B). The drives apply the RPDO at that SYNC
and answer it with TPDOs sampled at the SYNC, i.e. with the state from before the command: one SYNC
period of command latency is inherent to CiA 301 synchronous PDOs.

Units and signs: q_joint = direction·counts/counts_per_rad + offset; v_joint = direction·counts/s /
counts_per_rad_per_s; τ_joint = direction·‰·rated_torque/1000. The driver assumes 0x6076/0x6077
describe the torque *at the joint* (output-side scaling in the drive, or a direct drive); a gear
between motor and joint must be folded into the drive's configuration.

Velocity: without ``velocity_pdo`` the drives send no velocity and JointState.v is NaN — the host
differentiates q. With it, a joint's state spans two frames: `decode` keeps TPDO1 until the TPDO2 of
the same SYNC arrives (CiA 301 sends TPDO1 first; its lower COB-ID also wins arbitration) and returns
the merged state on TPDO2 (TPDO1 alone decodes to None). `cycle` forgets a TPDO1 left over from the
previous cycle, so a TPDO2 never gets paired with an older TPDO1.

Parameters (the profile's ``driver.params``; per-joint keys take one value or a list of n_joints):

=========================  =============================================================  ==========
key                        meaning                                                        default
=========================  =============================================================  ==========
node_ids                   CANopen node-ID of each joint's drive, unique, 1..127          required
counts_per_rad             position increments per rad of the drive (0x6064 units)        required
rated_torque_mNm           0x6076 per joint, mNm; bring-up refuses a drive reporting      read from
                           another value                                                  the drive
max_torque_permille        ±clamp of the target torque and 0x6072, ‰ of rated, 1..32767   1000
velocity_pdo               map 0x606C into TPDO2                                          false
counts_per_rad_per_s       0x606C units per rad/s (required with velocity_pdo)            —
direction                  +1 or -1 per joint                                             1
offset                     rad per joint, added after direction                           0
step_timeout_s             limit for each state-machine step / fault reset, (0, 60] s     0.5
=========================  =============================================================  ==========

Safety behaviour worth knowing: torque commands are clamped (never wrapped) to ±max_torque_permille
and I16; a non-finite command raises SafetyFault instead of reaching the bus; after `bring_up` a
statusword other than OPERATION ENABLED decodes as a fault (a drive that quick-stops or drops out
would otherwise silently stop producing torque); a failed bring-up disables every drive again.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

import can
import canopen
import numpy as np
from canopen.objectdictionary import (
    INTEGER8,
    INTEGER16,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    ObjectDictionary,
    ODRecord,
    ODVariable,
)
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hilctl.driver import (
    CycleFrames,
    DecodeError,
    Device,
    Driver,
    DriverError,
    EmulatedArm,
    JointState,
    Transport,
    frame_bits,
    param_error,
    param_number,
    param_per_joint,
)
from hilctl.errors import SafetyFault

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
MODE_CST, CST_SUPPORTED_BIT = 10, 1 << 9

# Controlword commands (§2.3).
CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION = 0x00, 0x02, 0x06, 0x07, 0x0F
CW_FAULT_RESET = 0x80  # acts on the rising edge of bit 7
CW_DISABLE_OPERATION = CW_SWITCH_ON

# Power states by statusword (mask, value), identical to canopen's State402.SW_MASK.
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON = ("NOT READY TO SWITCH ON", "SWITCH ON DISABLED",
                                                     "READY TO SWITCH ON", "SWITCHED ON")
OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE, FAULT = ("OPERATION ENABLED", "QUICK STOP ACTIVE",
                                                                      "FAULT REACTION ACTIVE", "FAULT")
UNKNOWN = "UNKNOWN"
_SW_STATES = (
    (0x4F, 0x00, NOT_READY), (0x4F, 0x40, SWITCH_ON_DISABLED), (0x6F, 0x21, READY), (0x6F, 0x23, SWITCHED_ON),
    (0x6F, 0x27, OPERATION_ENABLED), (0x6F, 0x07, QUICK_STOP_ACTIVE), (0x4F, 0x0F, FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, FAULT),
)
SW_FAULT_BIT = 0x0008

# EMCY error codes (CiA 301 classes; a few CiA 402 codes by name).
_EMCY_CODES = {
    0x2310: "continuous over-current", 0x3210: "DC link over-voltage", 0x3220: "DC link under-voltage",
    0x4310: "drive over-temperature", 0x7305: "incremental encoder fault", 0x8130: "life guard / heartbeat error",
    0x8210: "PDO not processed due to length error", 0x8611: "following error",
}
_EMCY_CLASSES = (
    (0xFF00, 0x0000, "error reset / no error"), (0xFF00, 0x1000, "generic error"), (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"), (0xF000, 0x4000, "temperature"), (0xFF00, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"), (0xFF00, 0x7000, "additional modules"), (0xF000, 0x8000, "monitoring"),
    (0xFF00, 0x9000, "external error"), (0xFF00, 0xF000, "additional functions"), (0xFF00, 0xFF00, "device specific"),
)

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
    for mask, value, name in _SW_STATES:
        if statusword & mask == value:
            return name
    return UNKNOWN


def emcy_text(code: int) -> str:
    name = _EMCY_CODES.get(code)
    if name is not None:
        return name
    for mask, value, text in _EMCY_CLASSES:
        if code & mask == value:
            return text
    return "unknown error class"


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


def _frame(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data))


def sync_frame() -> can.Message:
    return _frame(SYNC_ID, b"")


def nmt_frame(command: int, node_id: int) -> can.Message:
    return _frame(NMT_ID, bytes((command, node_id)))


# ------------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class Cia402Config:
    node_ids: tuple[int, ...]
    rated_torque_mNm: tuple[int, ...] | None  # None: read 0x6076 from each drive
    max_torque_permille: tuple[int, ...]
    counts_per_rad: tuple[float, ...]
    velocity_pdo: bool
    counts_per_rad_per_s: tuple[float, ...] | None
    direction: tuple[int, ...]
    offset: tuple[float, ...]
    step_timeout_s: float


KEYS = ("node_ids", "rated_torque_mNm", "max_torque_permille", "counts_per_rad", "velocity_pdo",
        "counts_per_rad_per_s", "direction", "offset", "step_timeout_s")


_bad, _number, _per_joint = param_error, param_number, param_per_joint


def _integers(key: str, raw: Any, values: list[float], lo: int, hi: int, what: str) -> tuple[int, ...]:
    if any(v != int(v) or not lo <= v <= hi for v in values):
        raise _bad(key, raw, f"expected {what}: integers in {lo}..{hi}")
    return tuple(int(v) for v in values)


def parse_params(params: Mapping[str, Any] | None, n_joints: int) -> Cia402Config:
    """Validate the profile's driver.params; every error names the key and the bad value."""
    if isinstance(n_joints, bool) or not isinstance(n_joints, int) or n_joints < 1:
        raise DriverError(f"CiA 402 driver needs at least one joint (got n_joints={n_joints!r})")
    params = {} if params is None else params
    if not isinstance(params, Mapping):
        raise DriverError(f"driver.params: expected a mapping (got {params!r})")
    n = n_joints
    for key in params:  # a misspelt `direction` silently defaulting to +1 would reverse a joint
        if key not in KEYS:
            raise _bad(key, params[key], f"unknown key; known keys: {', '.join(KEYS)}")

    if "node_ids" not in params:
        raise DriverError(f"driver.params.node_ids: required (a list of {n} CANopen node-IDs, 1..127)")
    raw_ids = params["node_ids"]
    if not isinstance(raw_ids, (list, tuple)) or len(raw_ids) != n:
        raise _bad("node_ids", raw_ids, f"expected a list of {n} node-IDs, one per joint")
    if any(isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= 127 for i in raw_ids):
        raise _bad("node_ids", raw_ids, "expected integers in 1..127")
    node_ids = tuple(raw_ids)
    dup = sorted({i for i in node_ids if node_ids.count(i) > 1})
    if dup:
        raise _bad("node_ids", list(raw_ids), f"duplicate node-ID(s) {', '.join(map(str, dup))}")

    rated_values = _per_joint(params, "rated_torque_mNm", n)
    rated = None
    if rated_values is not None:
        rated = _integers("rated_torque_mNm", params["rated_torque_mNm"], rated_values, 1, 0xFFFFFFFF,
                          "the motor rated torque 0x6076 in mNm")
    max_permille = _integers("max_torque_permille", params.get("max_torque_permille"),
                             _per_joint(params, "max_torque_permille", n, 1000), 1, I16_MAX,
                             "‰ of the rated torque (0x6072)")

    cpr = _per_joint(params, "counts_per_rad", n)
    if cpr is None:  # no default: a wrong scale would feed the controller a wrong pose
        raise DriverError(f"driver.params.counts_per_rad: required (position increments per rad, one value or "
                          f"a list of {n})")
    if any(x <= 0 for x in cpr):
        raise _bad("counts_per_rad", params["counts_per_rad"], "expected values > 0")

    velocity_pdo = params.get("velocity_pdo", False)
    if not isinstance(velocity_pdo, bool):
        raise _bad("velocity_pdo", velocity_pdo, "expected true or false")
    cprs = _per_joint(params, "counts_per_rad_per_s", n)
    if cprs is not None and any(x <= 0 for x in cprs):
        raise _bad("counts_per_rad_per_s", params["counts_per_rad_per_s"], "expected values > 0")
    if velocity_pdo and cprs is None:
        raise DriverError(f"driver.params.counts_per_rad_per_s: required with velocity_pdo: true (0x606C units "
                          f"per rad/s, one value or a list of {n})")

    direction = _per_joint(params, "direction", n, 1.0)
    if any(d not in (1.0, -1.0) for d in direction):
        raise _bad("direction", params["direction"], "expected +1 or -1 per joint")
    offset = _per_joint(params, "offset", n, 0.0)
    step = _number("step_timeout_s", params.get("step_timeout_s", 0.5))
    if not 0 < step <= 60:
        raise _bad("step_timeout_s", params["step_timeout_s"], "expected seconds in (0, 60]")
    return Cia402Config(node_ids, rated, max_permille, tuple(cpr), velocity_pdo,
                        None if cprs is None else tuple(cprs), tuple(int(d) for d in direction), tuple(offset), step)


# ------------------------------------------------------------------------------ object dictionary


def _var(name: str, index: int, subindex: int, data_type: int, access: str, default: int | None = None,
         mappable: bool = False) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type, var.access_type, var.default, var.pdo_mappable = data_type, access, default, mappable
    return var


def _entry(index: int, subindex: int, bits: int) -> int:
    return index << 16 | subindex << 8 | bits


# Factory PDO setup of the emulated drive: deliberately not the CST image (bring_up must remap it), and
# TPDO3 enabled (bring_up must switch unused PDOs off). Event-driven (255), which the emulator never sends.
_FACTORY_RPDO = {1: (True, (_entry(CONTROLWORD, 0, 16),))}
_FACTORY_TPDO = {1: (True, (_entry(STATUSWORD, 0, 16),)),
                 3: (True, (_entry(STATUSWORD, 0, 16), _entry(MODES_OF_OPERATION_DISPLAY, 0, 8)))}


def build_object_dictionary(node_id: int, rated_torque_mnm: int = 0, max_torque_permille: int = 1000
                            ) -> ObjectDictionary:
    """The objects this driver uses, as an in-code object dictionary (no EDS file). The host uses it
    for canopen's SDO and PDO API against any CiA 402 drive (the indices are standard); the emulated
    drive serves it through a LocalNode, with the values given here as factory defaults."""
    od = ObjectDictionary()
    od.node_id = node_id
    add = od.add_object
    add(_var("Device type", 0x1000, 0, UNSIGNED32, "ro", 0x00020192))  # profile 402, servo drive
    add(_var("Error register", 0x1001, 0, UNSIGNED8, "ro", 0))
    add(_var("Producer heartbeat time", 0x1017, 0, UNSIGNED16, "rw", 0))
    identity = ODRecord("Identity object", 0x1018)
    identity.add_member(_var("Highest sub-index supported", 0x1018, 0, UNSIGNED8, "const", 4))
    for sub, name in enumerate(("Vendor-ID", "Product code", "Revision number", "Serial number"), start=1):
        identity.add_member(_var(name, 0x1018, sub, UNSIGNED32, "ro", 0))
    add(identity)

    for kind, com_base, map_base, cob_base, factory in (("RPDO", 0x1400, 0x1600, RPDO1_BASE, _FACTORY_RPDO),
                                                        ("TPDO", 0x1800, 0x1A00, TPDO1_BASE, _FACTORY_TPDO)):
        for k in range(1, 5):
            valid, entries = factory.get(k, (False, ()))
            cob = cob_base + 0x100 * (k - 1) + node_id
            if kind == "TPDO":
                cob |= PDO_NO_RTR
            com = ODRecord(f"{kind}{k} communication parameter", com_base + k - 1)
            com.add_member(_var("Highest sub-index supported", com.index, 0, UNSIGNED8, "const",
                                5 if kind == "TPDO" else 2))
            com.add_member(_var(f"COB-ID used by {kind}", com.index, 1, UNSIGNED32, "rw",
                                cob if valid else cob | PDO_INVALID))
            com.add_member(_var("Transmission type", com.index, 2, UNSIGNED8, "rw", 255))
            if kind == "TPDO":
                com.add_member(_var("Inhibit time", com.index, 3, UNSIGNED16, "rw", 0))
                com.add_member(_var("Event timer", com.index, 5, UNSIGNED16, "rw", 0))
            add(com)
            mapping = ODRecord(f"{kind}{k} mapping parameter", map_base + k - 1)
            mapping.add_member(_var("Number of mapped objects", mapping.index, 0, UNSIGNED8, "rw", len(entries)))
            for sub in range(1, 9):
                value = entries[sub - 1] if sub <= len(entries) else 0
                mapping.add_member(_var(f"Mapped object {sub}", mapping.index, sub, UNSIGNED32, "rw", value))
            add(mapping)

    add(_var("Error code", ERROR_CODE, 0, UNSIGNED16, "ro", 0, mappable=True))
    add(_var("Controlword", CONTROLWORD, 0, UNSIGNED16, "rw", 0, mappable=True))
    add(_var("Statusword", STATUSWORD, 0, UNSIGNED16, "ro", 0x0240, mappable=True))
    add(_var("Modes of operation", MODES_OF_OPERATION, 0, INTEGER8, "rw", 0, mappable=True))
    add(_var("Modes of operation display", MODES_OF_OPERATION_DISPLAY, 0, INTEGER8, "ro", 0, mappable=True))
    add(_var("Position actual value", POSITION_ACTUAL, 0, INTEGER32, "ro", 0, mappable=True))
    add(_var("Velocity actual value", VELOCITY_ACTUAL, 0, INTEGER32, "ro", 0, mappable=True))
    add(_var("Target torque", TARGET_TORQUE, 0, INTEGER16, "rw", 0, mappable=True))
    add(_var("Max torque", MAX_TORQUE, 0, UNSIGNED16, "rw", max_torque_permille, mappable=True))
    add(_var("Torque demand", TORQUE_DEMAND, 0, INTEGER16, "ro", 0, mappable=True))
    add(_var("Motor rated torque", RATED_TORQUE, 0, UNSIGNED32, "ro", rated_torque_mnm))
    add(_var("Torque actual value", TORQUE_ACTUAL, 0, INTEGER16, "ro", 0, mappable=True))
    period = ODRecord("Interpolation time period", INTERPOLATION_PERIOD)
    period.add_member(_var("Highest sub-index supported", INTERPOLATION_PERIOD, 0, UNSIGNED8, "const", 2))
    period.add_member(_var("Interpolation time period value", INTERPOLATION_PERIOD, 1, UNSIGNED8, "rw", 1))
    period.add_member(_var("Interpolation time index", INTERPOLATION_PERIOD, 2, INTEGER8, "rw", -3))
    add(period)
    add(_var("Supported drive modes", SUPPORTED_DRIVE_MODES, 0, UNSIGNED32, "ro", CST_SUPPORTED_BIT))
    return od


# ------------------------------------------------------------------------------------- host side


def _sdo(node: canopen.RemoteNode, joint: int, what: str, fn: Callable[[], Any]) -> Any:
    """Run one SDO operation; failures become DriverErrors naming the node, the joint and the object."""
    try:
        return fn()
    except SdoCommunicationError as exc:
        raise DriverError(f"node {node.id} (joint {joint + 1}): no SDO answer {what} ({exc})") from None
    except SdoAbortedError as exc:
        raise DriverError(f"node {node.id} (joint {joint + 1}): SDO {what} refused: {exc}") from None
    except can.CanError as exc:
        raise DriverError(f"node {node.id} (joint {joint + 1}): CAN error {what}: {exc}") from None


def _upload(node: canopen.RemoteNode, index: int, subindex: int, fmt: str) -> int:
    layout = struct.Struct(fmt)
    data = node.sdo.upload(index, subindex)
    if len(data) < layout.size:
        raise SdoAbortedError(0x06070013)  # "data type does not match, length too low"
    return layout.unpack_from(data)[0]


def _download(node: canopen.RemoteNode, index: int, subindex: int, fmt: str, value: int) -> None:
    node.sdo.download(index, subindex, struct.pack(fmt, value))


class _Refused(Exception):
    """Internal: the drives did not come up; becomes a DriverError after disabling them again."""


class Cia402Driver(Driver):
    """Host side. The per-cycle path (`cycle`, `decode`) is a pure codec: no canopen objects, no SDO, no
    waiting. `bring_up` and `probe` also need ``transport.canopen_network()`` (a canopen.Network on the
    transport's bus and reader thread, as hilctl.plants.can.CanTransport provides) for SDO and NMT; the
    state machine itself runs over the transport's send/collect, like the cycle."""

    name = "cia402"

    def __init__(self, params: dict[str, Any], n_joints: int):
        super().__init__(params, n_joints)
        self.config = c = parse_params(params, n_joints)
        self._rated: list[int | None] = list(c.rated_torque_mNm) if c.rated_torque_mNm else [None] * self.n
        self._kinds: dict[int, tuple[str, int]] = {}
        for j, nid in enumerate(c.node_ids):
            self._kinds[TPDO1_BASE + nid] = ("tpdo1", j)
            self._kinds[EMCY_BASE + nid] = ("emcy", j)
            if c.velocity_pdo:
                self._kinds[TPDO2_BASE + nid] = ("tpdo2", j)
        self._rpdo_ids = tuple(RPDO1_BASE + nid for nid in c.node_ids)
        self._pending: dict[int, JointState] = {}  # velocity_pdo: TPDO1 waiting for its TPDO2
        self._last_sw: list[int | None] = [None] * self.n  # last statusword seen per joint
        self._running = False  # between a successful bring_up and shut_down
        self._pdos_live = False  # NMT start was sent: PDOs may flow

    # -- codec
    def rated_torque_mNm(self) -> list[int | None]:
        """0x6076 per joint as used for the ‰ conversion (from the profile, or read by bring_up)."""
        return list(self._rated)

    def _frames(self, controlwords: list[int], permille: list[int]) -> CycleFrames:
        self._pending.clear()
        frames = [_frame(cob, pack_rpdo1(cw, p))
                  for cob, cw, p in zip(self._rpdo_ids, controlwords, permille, strict=True)]
        frames.append(sync_frame())
        return CycleFrames(frames, expected=self.n)

    def permille(self, tau: np.ndarray) -> list[int]:
        """Joint torques (N·m) as clamped target torques (‰ of each drive's rated torque)."""
        tau = np.asarray(tau, dtype=float)
        if tau.shape != (self.n,):
            raise ValueError(f"expected {self.n} joint torques, got shape {tau.shape}")
        if not np.all(np.isfinite(tau)):  # last line of defence: never put a guessed torque on the bus
            bad = [int(j) + 1 for j in np.flatnonzero(~np.isfinite(tau))]
            raise SafetyFault(f"non-finite torque command for joint(s) {bad}")
        if None in self._rated:
            missing = [j + 1 for j, r in enumerate(self._rated) if r is None]
            raise DriverError(f"rated torque of joint(s) {missing} unknown: set driver.params.rated_torque_mNm or "
                              f"run bring_up (it reads 0x6076)")
        c = self.config
        return [torque_to_permille(c.direction[j] * float(tau[j]), self._rated[j], c.max_torque_permille[j])
                for j in range(self.n)]

    def cycle(self, tau: np.ndarray) -> CycleFrames:
        """RPDO1 per drive (controlword 0x0F, clamped ‰ torque), then SYNC; expects one state per drive."""
        return self._frames([CW_ENABLE_OPERATION] * self.n, self.permille(tau))

    def decode(self, msg: can.Message) -> tuple[int, JointState] | None:
        """TPDO1 (TPDO2 with velocity_pdo) → the joint's state, status = statusword, fault text when the
        fault bit is set or, after bring_up, the drive is not OPERATION ENABLED. An EMCY is a fault state
        too: q, v, tau NaN, status 0x0008 (the FAULT bits; an EMCY has no statusword); an EMCY "error
        reset" (code 0x00xx) decodes to None, as do SDO responses and heartbeats."""
        if msg.is_extended_id or msg.is_error_frame:
            return None
        kind = self._kinds.get(msg.arbitration_id)
        if kind is None:
            return None
        what, j = kind
        if msg.is_remote_frame:
            raise DecodeError(f"remote frame on 0x{msg.arbitration_id:03X} ({what} of node "
                              f"{self.config.node_ids[j]})")
        data = bytes(msg.data)
        if what == "tpdo1":
            state = self._tpdo1_state(j, *unpack_tpdo1(data))
            if self.config.velocity_pdo:
                self._pending[j] = state
                return None
            return j, state
        if what == "tpdo2":
            counts = unpack_tpdo2(data)
            state = self._pending.pop(j, None)
            if state is None:  # no TPDO1 of this cycle: an unpaired velocity is no joint state
                return None
            state.v = self.config.direction[j] * counts / self.config.counts_per_rad_per_s[j]
            return j, state
        code, register = unpack_emcy(data)
        if code & 0xFF00 == 0:  # "error reset / no error": not a fault, and no feedback either
            return None
        nid = self.config.node_ids[j]
        text = f"EMCY from node {nid}: error code 0x{code:04X} ({emcy_text(code)}), error register 0x{register:02X}"
        # An EMCY carries no statusword: status reads as the FAULT state bits, q/v/tau are unknown.
        return j, JointState(q=math.nan, v=math.nan, tau=math.nan, status=SW_FAULT_BIT, fault=text)

    def _tpdo1_state(self, j: int, sw: int, position: int, torque_permille: int) -> JointState:
        c = self.config
        self._last_sw[j] = sw
        d, rated = c.direction[j], self._rated[j]
        tau = math.nan if rated is None else d * torque_permille * rated / 1e6
        return JointState(q=d * position / c.counts_per_rad[j] + c.offset[j], v=math.nan, tau=tau, status=sw,
                          fault=self._statusword_fault(j, sw))

    def _statusword_fault(self, j: int, sw: int) -> str | None:
        nid = self.config.node_ids[j]
        if sw & SW_FAULT_BIT:
            return f"node {nid} in {state_of(sw)} (statusword 0x{sw:04X})"
        if self._running and state_of(sw) != OPERATION_ENABLED:
            return f"node {nid} left OPERATION ENABLED: {state_of(sw)} (statusword 0x{sw:04X})"
        return None

    def reply_filters(self) -> list[dict]:
        """TPDO1 (+TPDO2), EMCY, and for canopen's configuration phase SDO responses and heartbeat /
        boot-up: the transport's bus is opened with these filters and canopen shares that bus."""
        ids = []
        for nid in self.config.node_ids:
            ids += [TPDO1_BASE + nid, EMCY_BASE + nid, SDO_TX_BASE + nid, HEARTBEAT_BASE + nid]
            if self.config.velocity_pdo:
                ids.append(TPDO2_BASE + nid)
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def bits_per_cycle(self) -> int:
        per_drive = frame_bits(4) + frame_bits(8) + (frame_bits(4) if self.config.velocity_pdo else 0)
        return self.n * per_drive + frame_bits(0)

    # -- canopen helpers
    def _network(self, transport: Transport) -> canopen.Network:
        get = getattr(transport, "canopen_network", None)
        if get is None:
            raise DriverError("the CiA 402 driver needs a transport with canopen_network() for SDO/NMT "
                              f"(got {type(transport).__name__})")
        return get()

    def _attach_nodes(self, network: canopen.Network) -> list[canopen.RemoteNode]:
        """RemoteNodes for SDO and the PDO API, attached to the network without registering them in
        network.nodes (the transport may keep nodes of its own there)."""
        nodes = []
        for nid in self.config.node_ids:
            node = canopen.RemoteNode(nid, build_object_dictionary(nid))
            node.associate_network(network)
            nodes.append(node)
        return nodes

    @staticmethod
    def _detach_nodes(network: canopen.Network, nodes: list[canopen.RemoteNode]) -> None:
        for node in nodes:
            # PdoMap.save() subscribed the maps; remove_network() does not unsubscribe them, and the
            # cyclic phase must not decode every TPDO a second time in the reader thread.
            for pdo_map in list(node.tpdo.map.values()) + list(node.rpdo.map.values()):
                if pdo_map.cob_id is not None:
                    try:
                        network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
                    except (KeyError, ValueError):
                        pass
            try:
                node.remove_network()
            except Exception:  # noqa: BLE001 - cleanup must go on for the other nodes
                log.exception("CiA 402: detaching node %d from the canopen network failed", node.id)

    # -- bring-up
    def bring_up(self, transport: Transport) -> dict[int, JointState]:
        self._running = False
        self._pdos_live = False
        self._last_sw = [None] * self.n
        network = self._network(transport)
        nodes = self._attach_nodes(network)
        try:
            try:
                for node in nodes:
                    node.nmt.send_command(NMT_PRE_OPERATIONAL)
                # Every drive's torque target to zero before configuring any: a drive still enabled from an
                # earlier session keeps its last RPDO value while pre-operational.
                for j, node in enumerate(nodes):
                    self._check_and_zero(j, node)
                for j, node in enumerate(nodes):
                    self._configure(j, node)
                for node in nodes:
                    node.nmt.send_command(NMT_START)
                self._pdos_live = True
                states = self._walk_to_operation_enabled(transport, nodes)
            except BaseException as exc:  # leave no drive enabled
                try:
                    self._power_down(transport)
                except Exception:  # noqa: BLE001 - the original error is the one to report
                    log.exception("CiA 402: disabling the drives after a failed bring-up failed")
                if not isinstance(exc, Exception):  # KeyboardInterrupt, SystemExit: as they are
                    raise
                cause = str(exc) if isinstance(exc, (DriverError, _Refused)) else f"{type(exc).__name__}: {exc}"
                raise DriverError(f"CiA 402 bring-up failed: {cause}; every drive was sent disable "
                                  f"(0x07, 0x06) and NMT pre-operational") from exc
        finally:
            self._detach_nodes(network, nodes)
        self._running = True
        return states

    def _check_and_zero(self, j: int, node: canopen.RemoteNode) -> None:
        """The drive answers, supports CST, and its target torque is 0."""
        nid = node.id
        modes = None
        try:
            modes = _upload(node, SUPPORTED_DRIVE_MODES, 0, "<L")
        except SdoAbortedError as exc:  # optional on some firmware; 0x6061 is the real check
            log.warning("CiA 402 node %d: cannot read supported drive modes 0x6502 (%s)", nid, exc)
        except SdoCommunicationError as exc:
            raise DriverError(f"node {nid} (joint {j + 1}): no SDO answer reading 0x6502 ({exc}); is the "
                              f"drive powered and node-ID {nid} right?") from None
        if modes is not None and not modes & CST_SUPPORTED_BIT:
            raise DriverError(f"node {nid} (joint {j + 1}): does not support cyclic synchronous torque "
                              f"(0x6502 = 0x{modes:08X}, bit 9 clear)")
        _sdo(node, j, "writing target torque 0x6071 = 0", partial(_download, node, TARGET_TORQUE, 0, "<h", 0))

    def _configure(self, j: int, node: canopen.RemoteNode) -> None:
        """SDO phase for one drive (NMT pre-operational): torque limit, rated torque, PDO image, mode 10."""
        c, nid = self.config, node.id
        limit = c.max_torque_permille[j]
        _sdo(node, j, f"writing max torque 0x6072 = {limit}", partial(_download, node, MAX_TORQUE, 0, "<H", limit))
        got = _sdo(node, j, "reading max torque 0x6072", partial(_upload, node, MAX_TORQUE, 0, "<H"))
        if got != limit:
            raise DriverError(f"node {nid} (joint {j + 1}): max torque 0x6072 reads {got} after writing {limit}")

        rated = _sdo(node, j, "reading motor rated torque 0x6076", partial(_upload, node, RATED_TORQUE, 0, "<L"))
        if rated <= 0:
            raise DriverError(f"node {nid} (joint {j + 1}): motor rated torque 0x6076 is {rated} mNm; torque "
                              f"in ‰ cannot be converted")
        if c.rated_torque_mNm is not None and rated != c.rated_torque_mNm[j]:
            raise DriverError(f"driver.params.rated_torque_mNm[{j}]: {c.rated_torque_mNm[j]} mNm, but node {nid} "
                              f"reports 0x6076 = {rated} mNm; fix the profile (the ‰ scale depends on it)")
        self._rated[j] = rated

        self._configure_pdos(j, node)

        # The op_mode setter swallows errors: write 0x6060 and read 0x6061 back ourselves.
        _sdo(node, j, "writing modes of operation 0x6060 = 10",
             partial(_download, node, MODES_OF_OPERATION, 0, "<b", MODE_CST))
        deadline = time.monotonic() + c.step_timeout_s
        while True:
            shown = _sdo(node, j, "reading modes of operation display 0x6061",
                         partial(_upload, node, MODES_OF_OPERATION_DISPLAY, 0, "<b"))
            if shown == MODE_CST:
                break
            if time.monotonic() > deadline:
                raise DriverError(f"node {nid} (joint {j + 1}): modes of operation display 0x6061 = {shown} "
                                  f"{c.step_timeout_s:g} s after writing 0x6060 = 10 (CST)")
            time.sleep(0.005)

    def _configure_pdos(self, j: int, node: canopen.RemoteNode) -> None:
        """RPDO1/TPDO1 (and TPDO2) with canopen's PDO API — PdoMap.save() invalidates the COB-ID, clears
        the mapping, writes it, sets the count and re-validates (CiA 301) — then every other PDO switched
        off, and the result read back."""
        c, nid = self.config, node.id
        wanted = [("RPDO", 1, RPDO1_BASE + nid, RPDO1_MAP), ("TPDO", 1, TPDO1_BASE + nid, TPDO1_MAP)]
        if c.velocity_pdo:
            wanted.append(("TPDO", 2, TPDO2_BASE + nid, TPDO2_MAP))
        maps = []
        for kind, k, cob_id, entries in wanted:
            pdo_map = (node.rpdo if kind == "RPDO" else node.tpdo).map[k]
            pdo_map.clear()
            for index, subindex, bits in entries:
                if pdo_map.add_variable(index, subindex, bits) is None:
                    raise DriverError(f"node {nid}: object 0x{index:04X} missing from the driver's dictionary")
            pdo_map.cob_id = cob_id
            pdo_map.trans_type = TRANSMISSION_SYNC
            pdo_map.enabled = True
            pdo_map.rtr_allowed = kind == "RPDO"  # TPDOs: no RTR (bit 30 set); for RPDOs the bit is reserved
            pdo_map.inhibit_time = pdo_map.event_timer = pdo_map.sync_start_value = None
            _sdo(node, j, f"mapping {kind}{k} (0x{pdo_map.com_record.od.index:04X}/0x{pdo_map.map_array.od.index:04X})",
                 pdo_map.save)
            maps.append((pdo_map, cob_id, entries))

        used = {(kind, k) for kind, k, _, _ in wanted}
        for kind, pdos in (("RPDO", node.rpdo), ("TPDO", node.tpdo)):
            for k in range(1, 5):
                if (kind, k) in used:
                    continue
                index = pdos.map[k].com_record.od.index
                try:  # keep the drive's COB-ID, set only "invalid": changing the ID of a valid PDO is refused
                    cob = _upload(node, index, 1, "<L")
                    if not cob & PDO_INVALID:
                        _download(node, index, 1, "<L", cob | PDO_INVALID)
                except SdoAbortedError as exc:
                    if exc.code in (0x06020000, 0x06090011):  # the drive has no such PDO: nothing to switch off
                        continue
                    log.warning("CiA 402 node %d: cannot switch off %s%d (%s); it may load the bus", nid, kind, k,
                                exc)
                except SdoCommunicationError as exc:
                    raise DriverError(f"node {nid} (joint {j + 1}): no SDO answer switching off {kind}{k} "
                                      f"({exc})") from None

        for pdo_map, cob_id, entries in maps:
            com, mapping = pdo_map.com_record.od.index, pdo_map.map_array.od.index
            what = f"reading back {pdo_map.com_record.od.name} (0x{com:04X}/0x{mapping:04X})"
            raw_cob = _sdo(node, j, what, partial(_upload, node, com, 1, "<L"))
            trans = _sdo(node, j, what, partial(_upload, node, com, 2, "<B"))
            count = _sdo(node, j, what, partial(_upload, node, mapping, 0, "<B"))
            got = [_sdo(node, j, what, partial(_upload, node, mapping, s, "<L")) for s in range(1, count + 1)]
            want = [_entry(*e) for e in entries]
            if raw_cob & PDO_INVALID or raw_cob & 0x1FFFFFFF != cob_id or trans != TRANSMISSION_SYNC or got != want:
                raise DriverError(
                    f"node {nid} (joint {j + 1}): {pdo_map.com_record.od.name} reads back COB-ID 0x{raw_cob:08X}, "
                    f"transmission type {trans}, mapping [{', '.join(f'0x{e:08X}' for e in got)}]; expected "
                    f"0x{cob_id:03X} valid, type {TRANSMISSION_SYNC}, [{', '.join(f'0x{e:08X}' for e in want)}]")

    def _walk_to_operation_enabled(self, transport: Transport, nodes: list) -> dict[int, JointState]:
        """The CiA 402 power state machine over RPDO1 + SYNC exchanges with zero target torque, per drive
        from its own TPDO statusword: 0x06 → READY TO SWITCH ON, 0x07 → SWITCHED ON, 0x0F → OPERATION
        ENABLED. A drive in FAULT gets one fault reset (0x00, then 0x80: a rising edge of bit 7). Each
        drive must make its next step within step_timeout_s. 0x0F is only sent to a drive seen SWITCHED ON.

        A reply carries the state from before its own SYNC, so each step shows one exchange late and the
        command is repeated meanwhile (every command here holds the state it leads to)."""
        c, n = self.config, self.n
        step = c.step_timeout_s
        exchange_timeout = min(EXCHANGE_TIMEOUT_S, step)
        start = time.monotonic()
        limit = start + step * WALK_LIMIT_STEPS
        sw: list[int | None] = [None] * n
        last: dict[int, JointState] = {}
        since = [start] * n  # when each drive was first seen in its current state
        reset_phase: list[str | None] = [None] * n  # None, "low" (0x00 sent), "high" (0x80 sent)
        reset_at = [0.0] * n
        resets = [0] * n
        cw = [CW_SHUTDOWN] * n
        zero = [0] * n

        def who(j: int) -> str:
            return f"node {c.node_ids[j]} (joint {j + 1})"

        while True:
            started = time.monotonic()
            transport.send(self._frames(cw, zero).frames)
            states = transport.collect(self, n, exchange_timeout)
            _pace(started)
            now = time.monotonic()
            for j, s in states.items():
                if state_of(s.status) != state_of(sw[j]):
                    since[j] = now
                sw[j] = s.status
                last[j] = s
            done = True
            for j in range(n):
                state = state_of(sw[j])
                if sw[j] is None:
                    done = False
                    if now - since[j] > step:
                        pdos = f"TPDO1 0x{TPDO1_BASE + c.node_ids[j]:03X}" + (
                            f" + TPDO2 0x{TPDO2_BASE + c.node_ids[j]:03X}" if c.velocity_pdo else "")
                        raise _Refused(f"{who(j)}: no feedback ({pdos}) within {step:g} s of NMT start and SYNC")
                    continue
                if state in (FAULT, FAULT_REACTION_ACTIVE):
                    done = False
                    fault = last[j].fault or f"statusword 0x{sw[j]:04X}"
                    if reset_phase[j] is None:
                        if resets[j]:
                            raise _Refused(f"{who(j)} faulted again after its fault reset: {fault}"
                                           f"{self._error_code_text(nodes[j])}")
                        if state == FAULT:  # fault reaction active: wait for FAULT, then reset
                            log.warning("CiA 402 %s in FAULT at bring-up (%s): one fault reset", who(j), fault)
                            reset_phase[j], reset_at[j], resets[j] = "low", now, 1
                        elif now - since[j] > step:
                            raise _Refused(f"{who(j)} stays in FAULT REACTION ACTIVE for {step:g} s: {fault}")
                        cw[j] = CW_DISABLE_VOLTAGE
                    else:
                        if reset_phase[j] == "low":
                            reset_phase[j] = "high"
                        elif now - reset_at[j] > step:
                            raise _Refused(f"{who(j)} stays in FAULT after a fault reset (0x00 then 0x80): "
                                           f"{fault}{self._error_code_text(nodes[j])}")
                        cw[j] = CW_FAULT_RESET  # held high: only the edge resets
                    continue
                reset_phase[j] = None  # a reset, if any, is complete
                if state == OPERATION_ENABLED:
                    cw[j] = CW_ENABLE_OPERATION
                    continue
                done = False
                cw[j] = {SWITCHED_ON: CW_ENABLE_OPERATION, READY: CW_SWITCH_ON,
                         QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE}.get(state, CW_SHUTDOWN)
                if now - since[j] > step:
                    raise _Refused(f"{who(j)} still {state} {step:g} s after controlword 0x{cw[j]:02X} "
                                   f"(last statusword 0x{sw[j]:04X})")
            if done:
                return {j: last[j] for j in range(n)}
            if now > limit:
                left = ", ".join(f"{who(j)}: {state_of(sw[j])}" for j in range(n)
                                 if state_of(sw[j]) != OPERATION_ENABLED)
                raise _Refused(f"drives not in OPERATION ENABLED after {now - start:.2f} s: {left}")

    @staticmethod
    def _error_code_text(node: canopen.RemoteNode) -> str:
        """', error code 0x…' from 0x603F by SDO, for a fault message; empty when it cannot be read."""
        try:
            code = _upload(node, ERROR_CODE, 0, "<H")
        except Exception:  # noqa: BLE001 - only decorates an error message
            return ""
        return f", error code 0x603F = 0x{code:04X} ({emcy_text(code)})"

    # -- shut-down
    def shut_down(self, transport: Transport) -> None:
        """Zero torque (0x0F) for one cycle, then disable operation (0x07) and shut down (0x06), each with a
        SYNC and confirmed from the statuswords for up to step_timeout_s, then NMT pre-operational.
        Drives not known to be in OPERATION ENABLED get 0x06 throughout, so nothing is ever enabled here.
        Best effort: never raises."""
        self._running = False
        try:
            self._power_down(transport)
        except Exception:  # noqa: BLE001 - shut_down runs on every stop and must not raise
            log.exception("CiA 402 shut-down failed")

    def _power_down(self, transport: Transport) -> None:
        c, n = self.config, self.n
        if self._pdos_live:
            enabled = [state_of(s) == OPERATION_ENABLED for s in self._last_sw]
            self._exchange_best_effort(transport, [CW_ENABLE_OPERATION if e else CW_SHUTDOWN for e in enabled])
            self._step_down(transport, [CW_DISABLE_OPERATION if e else CW_SHUTDOWN for e in enabled],
                            (OPERATION_ENABLED,), "disable operation (0x07)")
            self._step_down(transport, [CW_SHUTDOWN] * n, (OPERATION_ENABLED, SWITCHED_ON, QUICK_STOP_ACTIVE),
                            "shutdown (0x06)")
        try:
            transport.send([nmt_frame(NMT_PRE_OPERATIONAL, nid) for nid in c.node_ids])
        except Exception:  # noqa: BLE001
            log.exception("CiA 402 shut-down: sending NMT pre-operational failed")
        self._pdos_live = False

    def _exchange_best_effort(self, transport: Transport, controlwords: list[int]) -> dict[int, JointState] | None:
        """One paced exchange; None when the transport failed (logged once per call)."""
        started = time.monotonic()
        try:
            transport.send(self._frames(controlwords, [0] * self.n).frames)
            states = transport.collect(self, self.n, min(EXCHANGE_TIMEOUT_S, self.config.step_timeout_s))
        except Exception:  # noqa: BLE001
            log.exception("CiA 402 shut-down: exchange with controlwords %s failed", controlwords)
            return None
        _pace(started)
        return states

    def _step_down(self, transport: Transport, controlwords: list[int], leave: tuple[str, ...], what: str) -> None:
        """Repeat one power-down command until no drive with a known statusword is in a state of `leave`."""
        deadline = time.monotonic() + self.config.step_timeout_s
        while True:
            if self._exchange_best_effort(transport, controlwords) is None:
                return  # the transport is broken: retrying at once would only spin
            stuck = [j for j in range(self.n) if state_of(self._last_sw[j]) in leave]
            if not stuck:
                return
            if time.monotonic() > deadline:
                log.warning("CiA 402 shut-down: %s not confirmed by %s", what,
                            ", ".join(f"node {self.config.node_ids[j]} ({state_of(self._last_sw[j])})"
                                      for j in stuck))
                return

    # -- preflight
    def probe(self, transport: Transport) -> dict[int, JointState]:
        """Statusword, position and error code by SDO, without enabling anything; a drive that does not
        answer is missing from the result. Torque (0x6077) and velocity (0x606C, with velocity_pdo) are read
        when possible, else NaN."""
        try:
            network = self._network(transport)
        except DriverError as exc:
            log.warning("CiA 402 probe: %s", exc)
            return {}
        nodes = self._attach_nodes(network)
        states = {}
        try:
            for j, node in enumerate(nodes):
                state = self._probe_one(j, node)
                if state is not None:
                    states[j] = state
        finally:
            self._detach_nodes(network, nodes)
        return states

    def _probe_one(self, j: int, node: canopen.RemoteNode) -> JointState | None:
        c, nid = self.config, node.id
        try:
            sw = _upload(node, STATUSWORD, 0, "<H")
        except SdoCommunicationError:
            return None
        except SdoAbortedError as exc:
            return JointState(math.nan, math.nan, math.nan, 0, f"node {nid} refuses to read statusword 0x6041: {exc}")

        problems = []

        def read(index: int, fmt: str, label: str, required: bool) -> int | None:
            try:
                return _upload(node, index, 0, fmt)
            except (SdoCommunicationError, SdoAbortedError) as exc:
                if required:
                    problems.append(f"cannot read {label} 0x{index:04X}: {exc}")
                return None

        position = read(POSITION_ACTUAL, "<l", "position actual", True)
        error = read(ERROR_CODE, "<H", "error code", True)
        d = c.direction[j]
        q = math.nan if position is None else d * position / c.counts_per_rad[j] + c.offset[j]
        rated = self._rated[j] if self._rated[j] is not None else read(RATED_TORQUE, "<L", "rated torque", False)
        torque = read(TORQUE_ACTUAL, "<h", "torque actual", False)
        tau = d * torque * rated / 1e6 if torque is not None and rated else math.nan
        v = math.nan
        if c.counts_per_rad_per_s is not None:
            velocity = read(VELOCITY_ACTUAL, "<l", "velocity actual", False)
            if velocity is not None:
                v = d * velocity / c.counts_per_rad_per_s[j]
        fault = None
        if sw & SW_FAULT_BIT:
            code = "" if error is None else f", error code 0x{error:04X} ({emcy_text(error)})"
            fault = f"node {nid} in {state_of(sw)} (statusword 0x{sw:04X}{code})"
        if problems:
            fault = "; ".join(([fault] if fault else []) + [f"node {nid}: {p}" for p in problems])
        return JointState(q=q, v=v, tau=tau, status=sw, fault=fault)



# ---------------------------------------------------------------------------------- device side

# The emulated drive's 0x6076 when the profile does not set rated_torque_mNm (the host then reads it).
EMULATED_RATED_TORQUE_MNM = 100_000

_STATUSWORDS = {SWITCH_ON_DISABLED: 0x0240, READY: 0x0231, SWITCHED_ON: 0x0233,
                OPERATION_ENABLED: 0x1237,  # bit 12: the drive follows the target torque (CSx modes)
                QUICK_STOP_ACTIVE: 0x0217, FAULT: 0x0218}

# Injected fault names (lower case, separators dropped) → EMCY / 0x603F codes; unknown names are
# reported as over-current, so an injected fault is never silently dropped.
_FAULT_CODES = {
    "overcurrent": 0x2310, "overvoltage": 0x3210, "undervoltage": 0x3220, "overtemp": 0x4310,
    "overtemperature": 0x4310, "mosovertemp": 0x4310, "motorovertemp": 0x4310, "encoder": 0x7305,
    "encoderfault": 0x7305, "communicationlost": 0x8130, "cantimeout": 0x8130, "timeout": 0x8130,
    "heartbeat": 0x8130, "followingerror": 0x8611,
}
_GENERIC_FAULT_CODE = 0x2310
INJECTABLE_FAULTS = frozenset(_FAULT_CODES)  # see drivers/mit.py

_ABORT_RANGE, _ABORT_ACCESS, _ABORT_STATE = 0x06090030, 0x06010000, 0x08000022
_ABORT_NOT_MAPPABLE, _ABORT_PDO_LENGTH, _ABORT_TOO_HIGH = 0x06040041, 0x06040042, 0x06090031


def _fault_code(name: str) -> int:
    return _FAULT_CODES.get("".join(ch for ch in name.lower() if ch.isalnum()), _GENERIC_FAULT_CODE)


def _error_register(code: int) -> int:
    """0x1001: bit 0 generic, 1 current, 2 voltage, 3 temperature, 4 communication."""
    cls = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}.get(code >> 12, 0)
    if code & 0xFF00 == 0x8100 or code & 0xFF00 == 0x8200:
        cls = 0x10
    return 0x01 | cls


@dataclass
class _Drive:
    joint: int
    node_id: int
    node: canopen.LocalNode
    state: str = SWITCH_ON_DISABLED
    mode: int = 0  # 0x6061
    prev_cw: int = 0  # for the fault-reset edge
    latched: list[tuple[int, int, bytes]] | None = None  # synchronous RPDO data, applied at the next SYNC
    demand: int = 0  # 0x6074, ‰
    error_code: int = 0
    error_register: int = 0
    pdo_length_error_sent: bool = False
    tx_maps: list[tuple[int, list[tuple[int, int, int]], int]] | None = None  # (COB-ID, entries, trans type)
    tx_counters: dict[int, int] | None = None


class Cia402Device(Device):
    """CiA 402 drives in CST for `hilctl emulate`, answering a real canopen master.

    Contract with the emulator (hilctl.emulator.EmulatorServer):

    - ``device = DEVICE(params, n_joints)`` — the same ``driver.params`` as the host (node_ids,
      rated_torque_mNm (100 N·m if absent), max_torque_permille, counts_per_rad, counts_per_rad_per_s,
      direction, offset).
    - ``device.attach(network: canopen.Network, arm: EmulatedArm) -> None`` — once, with a Network whose
      bus and Notifier are running (frames reach ``network.notify``). Creates one ``canopen.LocalNode``
      per drive on it (SDO server, NMT slave, EMCY producer; registered in ``network.nodes`` and in
      ``device.nodes`` by node-ID), subscribes SYNC (0x080), NMT (0x000) and the RPDO COB-IDs itself
      (LocalNode does no PDOs), sends each drive's boot-up and enters NMT pre-operational.
    - ``device.handle(msg, arm) -> []`` for every frame: all of this protocol is served through the
      network subscriptions, so handle() answers nothing (and never raises).
    - ``device.detach() -> None`` — unsubscribes, removes the LocalNodes, leaves the arm disabled.

    Everything runs in the network's reader thread, under one lock. Behaviour, per drive:

    - SDO: the object dictionary of `build_object_dictionary`; PDO parameters are checked like a
      CiA 301 device (no change while NMT operational, mapping only while the PDO is invalid and
      sub0 = 0, mapped objects must exist, be mappable and fit 64 bits); 0x6060 accepts 0 and 10.
    - RPDOs (only in NMT operational) with transmission type 0..240 are latched and applied at the next
      SYNC; event-driven ones (254/255) are written at once. A short RPDO sends EMCY 0x8210, once.
    - At each SYNC: injected faults are polled (``arm.fault(j)``); then, in NMT operational, the TPDOs
      (types 0..240, every n-th SYNC; event-driven TPDOs are not emulated) are sampled from the state
      *before* the command (``arm.state(j)`` in joint units, converted with the params); then the latched
      RPDO is applied and the controlword runs the 402 state machine; only in OPERATION ENABLED
      ``arm.set_torque(j, τ)`` with the target torque clamped by 0x6072, otherwise torque 0 and
      ``arm.set_enabled(j, False)``.
    - An injected fault → FAULT (statusword 0x0218), torque 0, 0x603F/0x1001 set and one EMCY (0x2310
      over-current unless the fault name says otherwise). A rising edge of controlword bit 7 calls
      ``arm.clear_fault(j)`` when the arm has it and returns to SWITCH ON DISABLED if ``arm.fault(j)`` is
      then None (EMCY "error reset"); otherwise the drive stays in FAULT.
    - A controlword written by SDO takes effect at once; leaving NMT operational from OPERATION ENABLED
      or QUICK STOP ACTIVE disables the drive (SWITCH ON DISABLED); NMT reset node / communication restores
      the factory dictionary (or its communication part), sends boot-up and enters pre-operational.
    """

    name = "cia402"

    def __init__(self, params: dict[str, Any], n_joints: int):
        super().__init__(params, n_joints)
        self.config = c = parse_params(params, n_joints)
        self.rated_torque_mNm = c.rated_torque_mNm or (EMULATED_RATED_TORQUE_MNM,) * self.n
        self.nodes: dict[int, canopen.LocalNode] = {}
        self._drives: list[_Drive] = []
        self._network: canopen.Network | None = None
        self._arm: EmulatedArm | None = None
        self._routes: dict[int, tuple[_Drive, int]] | None = None  # RPDO COB-ID → (drive, PDO number)
        self._subscribed: set[int] = set()
        self._lock = threading.RLock()
        self._warned_unattached = False

    # -- emulator contract
    def attach(self, network: canopen.Network, arm: EmulatedArm) -> None:
        with self._lock:
            if self._network is not None:
                raise RuntimeError("Cia402Device is already attached to a network")
            self._network, self._arm = network, arm
            c = self.config
            for j, nid in enumerate(c.node_ids):
                od = build_object_dictionary(nid, self.rated_torque_mNm[j], c.max_torque_permille[j])
                node = canopen.LocalNode(nid, od)
                network.create_node(node)
                node.add_read_callback(partial(self._on_read, j))
                node.add_write_callback(partial(self._on_write, j))
                self.nodes[nid] = node
                self._drives.append(_Drive(j, nid, node))
            self._subscribe(SYNC_ID, self._on_sync)
            self._subscribe(NMT_ID, self._on_nmt)
            for d in self._drives:
                for k in range(4):
                    self._subscribe(RPDO1_BASE + 0x100 * k + d.node_id, self._on_rpdo)
            for d in self._drives:  # power-on
                arm.set_torque(d.joint, 0.0)
                arm.set_enabled(d.joint, False)
                self._boot(d)
                self._poll_fault(d)

    def request_filters(self) -> list[dict]:
        """NMT, SYNC, and per drive the four RPDOs and SDO requests of the predefined connection set
        (a master that moves an RPDO to another COB-ID is not served through these filters)."""
        ids = [NMT_ID, SYNC_ID]
        for nid in self.config.node_ids:
            ids += [RPDO1_BASE + 0x100 * k + nid for k in range(4)] + [SDO_RX_BASE + nid]
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids]

    def detach(self) -> None:
        with self._lock:
            network, arm = self._network, self._arm
            if network is None:
                return
            for can_id, callback in self._subscribed:
                try:
                    network.unsubscribe(can_id, callback)
                except (KeyError, ValueError):
                    pass
            self._subscribed.clear()
            for d in self._drives:
                try:
                    del network[d.node_id]
                except KeyError:
                    pass
                arm.set_torque(d.joint, 0.0)
                arm.set_enabled(d.joint, False)
            self._network = self._arm = None
            self._drives, self.nodes, self._routes = [], {}, None

    def handle(self, msg: can.Message, arm: EmulatedArm) -> list[can.Message]:
        if self._network is None and not self._warned_unattached:
            self._warned_unattached = True
            log.warning("Cia402Device.handle() before attach(network, arm): the drives do not answer")
        return []

    def state(self, joint: int) -> str:
        """The emulated drive's CiA 402 power state."""
        with self._lock:
            return self._drives[joint].state

    def statusword(self, joint: int) -> int:
        with self._lock:
            return _STATUSWORDS[self._drives[joint].state]

    # -- helpers
    def _subscribe(self, can_id: int, callback: Callable) -> None:
        self._network.subscribe(can_id, callback)
        self._subscribed.add((can_id, callback))

    def _boot(self, d: _Drive) -> None:
        self._network.send_message(HEARTBEAT_BASE + d.node_id, b"\x00")
        d.node.nmt.send_command(NMT_PRE_OPERATIONAL)  # after boot-up a drive is pre-operational

    @staticmethod
    def _stored(d: _Drive, index: int, subindex: int = 0) -> bytes:
        try:
            return d.node.data_store[index][subindex]
        except KeyError:
            obj = d.node.object_dictionary[index]
            if isinstance(obj, ODRecord):
                obj = obj[subindex]
            return obj.encode_raw(obj.default)

    def _u(self, d: _Drive, index: int, subindex: int = 0) -> int:
        return int.from_bytes(self._stored(d, index, subindex), "little")

    def _store(self, d: _Drive, index: int, subindex: int, data: bytes) -> None:
        d.node.data_store.setdefault(index, {})[subindex] = bytes(data)

    def _operational(self, d: _Drive) -> bool:
        return d.node.nmt.state == "OPERATIONAL"

    def _mapping(self, d: _Drive, map_index: int) -> list[tuple[int, int, int]]:
        count = self._u(d, map_index, 0)
        entries = []
        for sub in range(1, count + 1):
            e = self._u(d, map_index, sub)
            entries.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return entries

    def _rpdo_routes(self) -> dict[int, tuple[_Drive, int]]:
        if self._routes is None:
            routes = {}
            for d in self._drives:
                for k in range(4):
                    cob = self._u(d, 0x1400 + k, 1)
                    if not cob & PDO_INVALID:
                        routes[cob & 0x7FF] = (d, k)
            self._routes = routes
        return self._routes

    def _tpdos(self, d: _Drive) -> list[tuple[int, list[tuple[int, int, int]], int]]:
        if d.tx_maps is None:
            maps = []
            for k in range(4):
                cob = self._u(d, 0x1800 + k, 1)
                trans = self._u(d, 0x1800 + k, 2)
                if not cob & PDO_INVALID and trans <= 240:
                    maps.append((cob & 0x7FF, self._mapping(d, 0x1A00 + k), trans))
            d.tx_maps, d.tx_counters = maps, {}
        return d.tx_maps

    # -- units
    def _drive_units(self, j: int, q: float, v: float, tau: float) -> tuple[int, int, int]:
        """(position increments, velocity units, torque ‰) of a joint state, clamped to their types."""
        c = self.config
        dr = c.direction[j]
        pos = _clamped_round(dr * (q - c.offset[j]) * c.counts_per_rad[j], I32_MIN, I32_MAX)
        vel = 0 if c.counts_per_rad_per_s is None else _clamped_round(dr * v * c.counts_per_rad_per_s[j],
                                                                       I32_MIN, I32_MAX)
        torque = _clamped_round(dr * tau / (self.rated_torque_mNm[j] / 1000.0) * 1000.0, I16_MIN, I16_MAX)
        return pos, vel, torque

    def _object_bytes(self, d: _Drive, index: int, subindex: int, sample: tuple[int, int, int]) -> bytes:
        pos, vel, torque = sample
        if index == STATUSWORD:
            return struct.pack("<H", _STATUSWORDS[d.state])
        if index == POSITION_ACTUAL:
            return struct.pack("<l", pos)
        if index == VELOCITY_ACTUAL:
            return struct.pack("<l", vel)
        if index == TORQUE_ACTUAL:
            return struct.pack("<h", torque)
        if index == MODES_OF_OPERATION_DISPLAY:
            return struct.pack("<b", d.mode)
        if index == ERROR_CODE:
            return struct.pack("<H", d.error_code)
        if index == TORQUE_DEMAND:
            return struct.pack("<h", d.demand)
        return self._stored(d, index, subindex)

    # -- canopen callbacks (reader thread)
    def _on_read(self, j: int, index: int, subindex: int, od: ODVariable, **_: Any) -> int | None:
        with self._lock:
            if not self._drives:
                return None
            d = self._drives[j]
            if index in (STATUSWORD, ERROR_CODE, 0x1001):
                self._poll_fault(d)
            if index == 0x1001:
                return d.error_register
            if index in (STATUSWORD, POSITION_ACTUAL, VELOCITY_ACTUAL, TORQUE_ACTUAL, MODES_OF_OPERATION_DISPLAY,
                         ERROR_CODE, TORQUE_DEMAND):
                sample = self._drive_units(j, *self._arm.state(j))
                return od.decode_raw(self._object_bytes(d, index, subindex, sample))
            return None

    def _on_write(self, j: int, index: int, subindex: int, od: ODVariable, data: bytes, **_: Any) -> None:
        """Runs before LocalNode stores `data`; raising SdoAbortedError refuses the write."""
        with self._lock:
            if not self._drives:
                return
            d = self._drives[j]
            if 0x1400 <= index <= 0x1BFF:
                self._check_pdo_write(d, index, subindex, bytes(data))
                d.tx_maps, self._routes = None, None
                if 0x1400 <= index <= 0x15FF and subindex == 1:  # listen on whatever COB-ID it gets
                    self._subscribe(int.from_bytes(data, "little") & 0x7FF, self._on_rpdo)
            elif index == MODES_OF_OPERATION:
                mode = struct.unpack("<b", bytes(data))[0]
                if mode not in (0, MODE_CST):  # 0x6502 advertises CST only
                    raise SdoAbortedError(_ABORT_RANGE)
                d.mode = mode
            elif index == CONTROLWORD:  # by SDO: at once
                self._apply_controlword(d, int.from_bytes(data, "little"))

    def _check_pdo_write(self, d: _Drive, index: int, subindex: int, data: bytes) -> None:
        if self._operational(d):
            raise SdoAbortedError(_ABORT_STATE)
        value = int.from_bytes(data, "little")
        if index < 0x1600 or 0x1800 <= index < 0x1A00:  # communication parameter
            if subindex == 1:
                old = self._u(d, index, 1)
                if value & (1 << 29):  # 29-bit COB-IDs are not supported
                    raise SdoAbortedError(_ABORT_RANGE)
                if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
                    raise SdoAbortedError(_ABORT_RANGE)  # the ID of a valid PDO cannot change
            elif subindex == 2 and 241 <= value <= 251:
                raise SdoAbortedError(_ABORT_RANGE)
            return
        com_index = index - 0x200
        if not self._u(d, com_index, 1) & PDO_INVALID:
            raise SdoAbortedError(_ABORT_ACCESS)  # mapping of a valid PDO
        if subindex != 0:
            if self._u(d, index, 0) != 0:
                raise SdoAbortedError(_ABORT_ACCESS)  # mapping entries only while sub0 = 0
            return
        if value > 8:
            raise SdoAbortedError(_ABORT_TOO_HIGH)
        receive, total = index < 0x1800, 0
        for sub in range(1, value + 1):
            e = self._u(d, index, sub)
            obj_index, obj_sub, bits = e >> 16, (e >> 8) & 0xFF, e & 0xFF
            try:
                obj = d.node.object_dictionary[obj_index]
                if isinstance(obj, ODRecord):
                    obj = obj[obj_sub]
            except KeyError:
                raise SdoAbortedError(_ABORT_NOT_MAPPABLE) from None
            if not obj.pdo_mappable or bits != len(obj) or not (obj.writable if receive else obj.readable):
                raise SdoAbortedError(_ABORT_NOT_MAPPABLE)
            total += bits
        if total > 64:
            raise SdoAbortedError(_ABORT_PDO_LENGTH)

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            route = self._rpdo_routes().get(can_id) if self._drives else None
            if route is None:
                return
            d, k = route
            if not self._operational(d):
                return
            entries = self._mapping(d, 0x1600 + k)
            size = sum(bits for _, _, bits in entries) // 8
            if len(data) < size:
                if not d.pdo_length_error_sent:
                    d.pdo_length_error_sent = True
                    d.node.emcy.send(0x8210, _error_register(0x8210))
                return
            values, offset = [], 0
            for index, subindex, bits in entries:
                values.append((index, subindex, bytes(data[offset:offset + bits // 8])))
                offset += bits // 8
            if self._u(d, 0x1400 + k, 2) <= 240:
                d.latched = values  # the last one before the SYNC wins
            else:
                for index, subindex, raw in values:
                    self._store(d, index, subindex, raw)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            arm = self._arm
            for d in self._drives:
                self._poll_fault(d)
                if not self._operational(d):
                    continue
                sample = self._drive_units(d.joint, *arm.state(d.joint))  # before this SYNC's command
                for cob, entries, trans in self._tpdos(d):
                    count = d.tx_counters.get(cob, 0) + 1
                    if count < max(trans, 1):
                        d.tx_counters[cob] = count
                        continue
                    d.tx_counters[cob] = 0
                    payload = b"".join(self._object_bytes(d, i, s, sample)[:bits // 8] for i, s, bits in entries)
                    self._network.send_message(cob, payload)
                if d.latched is not None:
                    for index, subindex, raw in d.latched:
                        self._store(d, index, subindex, raw)
                    d.latched = None
                self._apply_controlword(d, self._u(d, CONTROLWORD))
                self._apply_torque(d)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """After the NmtSlave's own handler (subscribed first) has changed the NMT state."""
        if len(data) < 2:
            return
        command, target = data[0], data[1]
        with self._lock:
            for d in self._drives:
                if target not in (0, d.node_id):
                    continue
                if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                    keep = {} if command == NMT_RESET_NODE else {i: v for i, v in d.node.data_store.items()
                                                                  if i >= 0x2000}
                    d.node.data_store.clear()
                    d.node.data_store.update(keep)
                    d.tx_maps, self._routes, d.latched = None, None, None
                    if command == NMT_RESET_NODE:
                        if d.state != FAULT:
                            d.state = SWITCH_ON_DISABLED
                        d.mode, d.prev_cw, d.pdo_length_error_sent = 0, 0, False
                    self._boot(d)
                if not self._operational(d) and d.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE):
                    d.state = SWITCH_ON_DISABLED
                self._apply_torque(d)

    # -- the drive
    def _poll_fault(self, d: _Drive) -> None:
        name = self._arm.fault(d.joint)
        if name is None or d.state == FAULT:
            return
        code = _fault_code(name)
        d.state, d.error_code, d.error_register = FAULT, code, _error_register(code)
        self._apply_torque(d)
        log.info("emulated CiA 402 node %d: fault %r → FAULT, EMCY 0x%04X", d.node_id, name, code)
        d.node.emcy.send(code, d.error_register)

    def _apply_controlword(self, d: _Drive, cw: int) -> None:
        rising = bool(cw & CW_FAULT_RESET and not d.prev_cw & CW_FAULT_RESET)
        d.prev_cw = cw
        before = d.state
        if d.state == FAULT:
            if rising:
                clear = getattr(self._arm, "clear_fault", None)
                if clear is not None:
                    clear(d.joint)
                if self._arm.fault(d.joint) is None:
                    d.state, d.error_code, d.error_register = SWITCH_ON_DISABLED, 0, 0
                    d.node.emcy.reset()
        elif not cw & CW_FAULT_RESET:  # with bit 7 set, only a fault reset is a command
            s = d.state
            if not cw & 0x02:  # disable voltage
                d.state = SWITCH_ON_DISABLED
            elif not cw & 0x04:  # quick stop
                d.state = QUICK_STOP_ACTIVE if s == OPERATION_ENABLED else (
                    s if s == QUICK_STOP_ACTIVE else SWITCH_ON_DISABLED)
            elif not cw & 0x01:  # shutdown
                if s in (SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED):
                    d.state = READY
            elif not cw & 0x08:  # switch on / disable operation
                if s in (READY, OPERATION_ENABLED):
                    d.state = SWITCHED_ON
            else:  # enable operation (from READY only as far as SWITCHED ON)
                d.state = {SWITCHED_ON: OPERATION_ENABLED, QUICK_STOP_ACTIVE: OPERATION_ENABLED,
                           READY: SWITCHED_ON}.get(s, s)
        if d.state != before:
            self._apply_torque(d)

    def _apply_torque(self, d: _Drive) -> None:
        arm, j = self._arm, d.joint
        if d.state != OPERATION_ENABLED:
            d.demand = 0
            arm.set_torque(j, 0.0)
            arm.set_enabled(j, False)
            return
        target = struct.unpack("<h", self._stored(d, TARGET_TORQUE))[0]
        limit = min(self._u(d, MAX_TORQUE), I16_MAX)
        d.demand = min(max(target, -limit), limit)
        if not arm.enabled(j):
            arm.set_enabled(j, True)
        arm.set_torque(j, self.config.direction[j] * d.demand * self.rated_torque_mNm[j] / 1e6)


def _pace(started: float) -> None:
    """Sleep out the rest of MIN_EXCHANGE_PERIOD_S since `started`: never flood the bus with SYNCs."""
    rest = started + MIN_EXCHANGE_PERIOD_S - time.monotonic()
    if rest > 0:
        time.sleep(rest)


def _clamped_round(x: float, lo: int, hi: int) -> int:
    if not math.isfinite(x):
        return 0 if math.isnan(x) else (hi if x > 0 else lo)
    return min(max(round(x), lo), hi)


DRIVER = Cia402Driver
DEVICE = Cia402Device
