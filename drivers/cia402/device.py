"""The emulated CiA 402 drive, for `hilctl emulate` and the tests."""

from __future__ import annotations

import logging
import math
import struct
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any

import can
import canopen
import hilctl_drivers.cia402.watch as watch  # not `from hilctl_drivers.cia402`: the package imports this module
from canopen.objectdictionary import (
    ODRecord,
    ODVariable,
)
from canopen.sdo import SdoAbortedError
from hilctl_drivers.cia402.dictionary import build_object_dictionary
from hilctl_drivers.cia402.params import parse_params
from hilctl_drivers.cia402.protocol import (
    CONTROLWORD,
    CW_FAULT_RESET,
    ERROR_CODE,
    FAULT,
    HEARTBEAT_BASE,
    I16_MAX,
    I16_MIN,
    I32_MAX,
    I32_MIN,
    MAX_TORQUE,
    MODE_CST,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    NMT_ID,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    OPERATION_ENABLED,
    PDO_INVALID,
    POSITION_ACTUAL,
    QUICK_STOP_ACTIVE,
    READY,
    RPDO1_BASE,
    SDO_RX_BASE,
    STATUSWORD,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    SYNC_ID,
    TARGET_TORQUE,
    TORQUE_ACTUAL,
    TORQUE_DEMAND,
    VELOCITY_ACTUAL,
    error_register,
)

from hilctl.driver import (
    Device,
    EmulatedArm,
)

log = logging.getLogger(__name__)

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
    consumer: watch.Consumer | None = None  # 0x1016 / 0x6007: the drive's watchdog on the host's heartbeat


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
        self._factory: dict[str, list] = {}

    def set_factory(self, motor_config: Mapping[str, Any], bus_bitrate: int) -> None:
        """The drives' factory objects (watch.factory_config): 0x6076, 0x1018, 0x1016 (default 0: no
        watchdog), 0x6007 (default 0: no action)."""
        factory = watch.factory_config(motor_config, self.n)
        if "rated_torque_mNm" in factory:
            self.rated_torque_mNm = tuple(int(v) for v in factory["rated_torque_mNm"])
        self._factory = factory

    def _factory_value(self, key: str, j: int, default: float) -> int:
        return int(self._factory[key][j]) if key in self._factory else default

    # -- emulator contract
    def attach(self, network: canopen.Network, arm: EmulatedArm) -> None:
        with self._lock:
            if self._network is not None:
                raise RuntimeError("Cia402Device is already attached to a network")
            self._network, self._arm = network, arm
            c = self.config
            host = c.heartbeat_node_id
            for j, nid in enumerate(c.node_ids):
                identity = tuple(self._factory_value(k, j, 0) for k in watch.IDENTITY_FIELDS)
                ms = round(float(self._factory["timeout_s"][j]) * 1000) if "timeout_s" in self._factory else 0
                consumer = watch.Consumer(host, ms, self._factory_value("abort_connection_option", j, 0))
                od = build_object_dictionary(nid, self.rated_torque_mNm[j], c.max_torque_permille[j], identity,
                                             watch.consumer_entry(host, ms) if ms else 0, consumer.option)
                node = canopen.LocalNode(nid, od)
                network.create_node(node)
                node.add_read_callback(partial(self._on_read, j))
                node.add_write_callback(partial(self._on_write, j))
                self.nodes[nid] = node
                self._drives.append(_Drive(j, nid, node, consumer=consumer))
                _set_watchdog(arm, j, consumer.watchdog_s())
            self._subscribe(SYNC_ID, self._on_sync)
            self._subscribe(NMT_ID, self._on_nmt)
            self._subscribe(HEARTBEAT_BASE + host, self._on_heartbeat)
            if hasattr(arm, "trip_listeners"):
                arm.trip_listeners.append(self._on_watchdog)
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
        ids = [NMT_ID, SYNC_ID, HEARTBEAT_BASE + self.config.heartbeat_node_id]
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
        pos = _clamped_round(c.motor_position(j, q) * c.counts_per_rad[j], I32_MIN, I32_MAX)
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
            elif index in (watch.CONSUMER_HEARTBEAT, watch.ABORT_CONNECTION):
                value = int.from_bytes(data, "little", signed=index == watch.ABORT_CONNECTION)
                if index == watch.ABORT_CONNECTION and value not in range(4):
                    raise SdoAbortedError(_ABORT_RANGE)
                d.consumer.write(index, value)
                _set_watchdog(self._arm, j, d.consumer.watchdog_s())

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """The host's heartbeat: every drive that consumes it starts its watchdog over."""
        with self._lock:
            for d in self._drives:
                if d.consumer is not None and d.consumer.watchdog_s() is not None:
                    feed = getattr(self._arm, "feed_watchdog", None)
                    if feed is not None:
                        feed(d.joint)

    def _on_watchdog(self, joint: int) -> None:
        """The arm disabled this drive's motor: its heartbeat consumer timed out. The drive does what 0x6007
        says (1 fault, 2 disable voltage, 3 quick stop) and sends EMCY 0x8130 (heartbeat error)."""
        with self._lock:
            if not self._drives:
                return
            d = self._drives[joint]
            option = d.consumer.option if d.consumer is not None else watch.ABORT_NONE
            if option == watch.ABORT_FAULT:
                d.state, d.error_code, d.error_register = FAULT, 0x8130, error_register(0x8130)
            elif option == watch.ABORT_DISABLE_VOLTAGE:
                d.state = SWITCH_ON_DISABLED
            elif option == watch.ABORT_QUICK_STOP and d.state == OPERATION_ENABLED:
                d.state = QUICK_STOP_ACTIVE
            self._apply_torque(d)
            d.node.emcy.send(0x8130, error_register(0x8130))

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
                    d.node.emcy.send(0x8210, error_register(0x8210))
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
        d.state, d.error_code, d.error_register = FAULT, code, error_register(code)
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



def _set_watchdog(arm: EmulatedArm, joint: int, seconds: float | None) -> None:
    set_ = getattr(arm, "set_watchdog", None)  # an arm without watchdogs (a test's) has none to set
    if set_ is not None:
        set_(joint, seconds)


def _clamped_round(x: float, lo: int, hi: int) -> int:
    if not math.isfinite(x):
        return 0 if math.isnan(x) else (hi if x > 0 else lo)
    return min(max(round(x), lo), hi)
