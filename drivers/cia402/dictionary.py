"""The object dictionary the host and the emulated drive share (no EDS file)."""

from __future__ import annotations

import logging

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
from hilctl_drivers.cia402.protocol import (
    CONTROLWORD,
    CST_SUPPORTED_BIT,
    ERROR_CODE,
    INTERPOLATION_PERIOD,
    MAX_TORQUE,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    PDO_INVALID,
    PDO_NO_RTR,
    POSITION_ACTUAL,
    RATED_TORQUE,
    RPDO1_BASE,
    STATUSWORD,
    SUPPORTED_DRIVE_MODES,
    TARGET_TORQUE,
    TORQUE_ACTUAL,
    TORQUE_DEMAND,
    TPDO1_BASE,
    VELOCITY_ACTUAL,
)

log = logging.getLogger(__name__)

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


def build_object_dictionary(node_id: int, rated_torque_mnm: int = 0, max_torque_permille: int = 1000,
                            identity_values: tuple[int, int, int, int] = (0, 0, 0, 0), consumer: int = 0,
                            abort_option: int = 0) -> ObjectDictionary:
    """The objects this driver uses, as an in-code object dictionary (no EDS file). The host uses it
    for canopen's SDO and PDO API against any CiA 402 drive (the indices are standard); the emulated
    drive serves it through a LocalNode, with the values given here as factory defaults."""
    od = ObjectDictionary()
    od.node_id = node_id
    add = od.add_object
    add(_var("Device type", 0x1000, 0, UNSIGNED32, "ro", 0x00020192))  # profile 402, servo drive
    add(_var("Error register", 0x1001, 0, UNSIGNED8, "ro", 0))
    consumers = ODRecord("Consumer heartbeat time", 0x1016)  # the drive's watchdog on the host's heartbeat
    consumers.add_member(_var("Highest sub-index supported", 0x1016, 0, UNSIGNED8, "const", 1))
    consumers.add_member(_var("Consumer heartbeat time 1", 0x1016, 1, UNSIGNED32, "rw", consumer))
    add(consumers)
    add(_var("Producer heartbeat time", 0x1017, 0, UNSIGNED16, "rw", 0))
    identity = ODRecord("Identity object", 0x1018)
    identity.add_member(_var("Highest sub-index supported", 0x1018, 0, UNSIGNED8, "const", 4))
    for sub, name in enumerate(("Vendor-ID", "Product code", "Revision number", "Serial number"), start=1):
        identity.add_member(_var(name, 0x1018, sub, UNSIGNED32, "ro", identity_values[sub - 1]))
    add(identity)
    add(_var("Abort connection option code", 0x6007, 0, INTEGER16, "rw", abort_option))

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
