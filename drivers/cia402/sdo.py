"""SDO work of the CiA 402 bring-up: one operation's failure as a DriverError naming node, joint and
object, and the PDO process image configured with canopen's PDO API and read back."""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from functools import partial
from typing import Any

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from hilctl_drivers.cia402.dictionary import _entry
from hilctl_drivers.cia402.params import Cia402Config
from hilctl_drivers.cia402.protocol import (
    PDO_INVALID,
    RPDO1_BASE,
    RPDO1_MAP,
    TPDO1_BASE,
    TPDO1_MAP,
    TPDO2_BASE,
    TPDO2_MAP,
    TRANSMISSION_SYNC,
)

from hilctl.driver import DriverError

log = logging.getLogger(__name__)
# canopen logs its own abort of a transfer that timed out ("Transfer aborted by client with code
# 0x05040000") at error level, once per try, and then raises; hilctl names the silent drive from that
# exception, in words, once. Its other errors still show.
logging.getLogger("canopen.sdo.client").addFilter(lambda record: "aborted by client" not in record.getMessage())


def sdo(node: canopen.RemoteNode, joint: int, what: str, fn: Callable[[], Any]) -> Any:
    """Run one SDO operation; failures become DriverErrors naming the node, the joint and the object."""
    try:
        return fn()
    except SdoCommunicationError as exc:
        raise DriverError(f"node {node.id} (joint {joint + 1}): no SDO answer {what} ({exc})") from None
    except SdoAbortedError as exc:
        raise DriverError(f"node {node.id} (joint {joint + 1}): SDO {what} refused: {exc}") from None
    except can.CanError as exc:
        raise DriverError(f"node {node.id} (joint {joint + 1}): CAN error {what}: {exc}") from None


def upload(node: canopen.RemoteNode, index: int, subindex: int, fmt: str) -> int:
    layout = struct.Struct(fmt)
    data = node.sdo.upload(index, subindex)
    if len(data) < layout.size:
        raise SdoAbortedError(0x06070013)  # "data type does not match, length too low"
    return layout.unpack_from(data)[0]


def download(node: canopen.RemoteNode, index: int, subindex: int, fmt: str, value: int) -> None:
    node.sdo.download(index, subindex, struct.pack(fmt, value))


def configure_pdos(c: Cia402Config, j: int, node: canopen.RemoteNode) -> None:
    """RPDO1/TPDO1 (and TPDO2) with canopen's PDO API — PdoMap.save() invalidates the COB-ID, clears
    the mapping, writes it, sets the count and re-validates (CiA 301) — then every other PDO switched
    off, and the result read back."""
    nid = node.id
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
        sdo(node, j, f"mapping {kind}{k} (0x{pdo_map.com_record.od.index:04X}/0x{pdo_map.map_array.od.index:04X})",
             pdo_map.save)
        maps.append((pdo_map, cob_id, entries))

    used = {(kind, k) for kind, k, _, _ in wanted}
    for kind, pdos in (("RPDO", node.rpdo), ("TPDO", node.tpdo)):
        for k in range(1, 5):
            if (kind, k) in used:
                continue
            index = pdos.map[k].com_record.od.index
            try:  # keep the drive's COB-ID, set only "invalid": changing the ID of a valid PDO is refused
                cob = upload(node, index, 1, "<L")
                if not cob & PDO_INVALID:
                    download(node, index, 1, "<L", cob | PDO_INVALID)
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
        raw_cob = sdo(node, j, what, partial(upload, node, com, 1, "<L"))
        trans = sdo(node, j, what, partial(upload, node, com, 2, "<B"))
        count = sdo(node, j, what, partial(upload, node, mapping, 0, "<B"))
        got = [sdo(node, j, what, partial(upload, node, mapping, s, "<L")) for s in range(1, count + 1)]
        want = [_entry(*e) for e in entries]
        if raw_cob & PDO_INVALID or raw_cob & 0x1FFFFFFF != cob_id or trans != TRANSMISSION_SYNC or got != want:
            raise DriverError(
                f"node {nid} (joint {j + 1}): {pdo_map.com_record.od.name} reads back COB-ID 0x{raw_cob:08X}, "
                f"transmission type {trans}, mapping [{', '.join(f'0x{e:08X}' for e in got)}]; expected "
                f"0x{cob_id:03X} valid, type {TRANSMISSION_SYNC}, [{', '.join(f'0x{e:08X}' for e in want)}]")
