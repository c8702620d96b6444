"""The CiA 402 drives' own watchdog on the host, and the configuration lock's reading of each drive.

The host produces a heartbeat (CiA 301: COB-ID 0x700 + its node-ID, one byte, its NMT state) with the
interface's periodic send — in the kernel on SocketCAN, so it stops when the process does, however it
ends. Each drive consumes it: 0x1016 sub 1 = (host node-ID << 16) | time in ms, and 0x6007 (abort
connection option code) says what the drive does when the heartbeat stops: 3, a quick stop. Both are
read back. The factory default of the emulated drive, as of real ones, is no consumer (0x1016 = 0).
"""

from __future__ import annotations

import math
from typing import Any

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from hilctl_drivers.cia402.protocol import (
    HEARTBEAT_BASE,
    MAX_TORQUE,
    MODES_OF_OPERATION,
    MODES_OF_OPERATION_DISPLAY,
    RATED_TORQUE,
)
from hilctl_drivers.common import frame

from hilctl.driver import DriverError

CONSUMER_HEARTBEAT, PRODUCER_HEARTBEAT, IDENTITY, ABORT_CONNECTION = 0x1016, 0x1017, 0x1018, 0x6007
ABORT_NONE, ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 0, 1, 2, 3
HEARTBEAT_OPERATIONAL = 0x05
DEFAULT_HOST_NODE_ID = 127
HEARTBEATS_PER_TIMEOUT = 4  # the host's heartbeat period is a quarter of the drives' consumer time

IDENTITY_FIELDS = ("vendor_id", "product_code", "revision", "serial")


def consumer_entry(host_node_id: int, time_ms: int) -> int:
    return (host_node_id & 0x7F) << 16 | (time_ms & 0xFFFF)


def parse_consumer(value: int) -> tuple[int, int]:
    """(producer node-ID, time in ms) of a 0x1016 entry; time 0 means not watched."""
    return value >> 16 & 0x7F, value & 0xFFFF


def consumer_ms(seconds: float) -> int:
    """0x1016's time for a watchdog of `seconds` (ms, rounded up, at most 65535)."""
    ms = math.ceil(seconds * 1000 - 1e-9)
    if not 1 <= ms <= 0xFFFF:
        raise DriverError(f"driver.params.watchdog_s: {seconds:g} s does not fit the consumer heartbeat time "
                          f"0x1016 (1..65535 ms)")
    return ms


def heartbeat_frame(host_node_id: int) -> can.Message:
    return frame(HEARTBEAT_BASE + host_node_id, bytes((HEARTBEAT_OPERATIONAL,)))


def _read(node: canopen.RemoteNode, index: int, sub: int | None = None) -> Any:
    """An object's value by canopen's SDO variables (`node.sdo[index].raw`); None when the drive has none."""
    try:
        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        return var.raw
    except (SdoAbortedError, KeyError):
        return None


def configure_drive(j: int, node: canopen.RemoteNode, host_node_id: int, time_ms: int,
                    rated_mnm: int | None) -> tuple[dict, list[str]]:
    """Set the drive's heartbeat consumer and abort option, read them back with what the drive says of
    itself; (its configuration, its mismatches with the profile as one-line texts)."""
    who = f"joint {j + 1} (node {node.id})"
    want = consumer_entry(host_node_id, time_ms)
    try:
        node.sdo[CONSUMER_HEARTBEAT][1].raw = want
        node.sdo[ABORT_CONNECTION].raw = ABORT_QUICK_STOP
    except SdoAbortedError as exc:
        return {}, [f"{who}: refuses its watchdog (0x1016 consumer heartbeat time, 0x6007 abort connection "
                    f"option): {exc}"]
    except SdoCommunicationError as exc:
        raise DriverError(f"node {node.id} (joint {j + 1}): no SDO answer setting its watchdog 0x1016 ({exc}); is "
                          f"the drive powered and "
                          f"its node-ID {node.id} right?") from None
    consumer, option = _read(node, CONSUMER_HEARTBEAT, 1), _read(node, ABORT_CONNECTION)
    producer, ms = parse_consumer(consumer or 0)
    config = {
        "op_mode": _read(node, MODES_OF_OPERATION), "op_mode_display": _read(node, MODES_OF_OPERATION_DISPLAY),
        "rated_torque_mNm": _read(node, RATED_TORQUE), "max_torque_permille": _read(node, MAX_TORQUE),
        "timeout_s": ms / 1000, "heartbeat_from_node": producer, "abort_connection_option": option,
        "heartbeat_producer_ms": _read(node, PRODUCER_HEARTBEAT),
        **{name: _read(node, IDENTITY, sub) for sub, name in enumerate(IDENTITY_FIELDS, start=1)},
        "watchdog": f"consumer heartbeat 0x1016 on the host's heartbeat (node {host_node_id}); 0x6007 = 3 (quick "
                    f"stop)",
    }
    problems = []
    if consumer != want:
        problems.append(f"{who}: 0x1016 sub 1 (consumer heartbeat) reads 0x{consumer or 0:08X} after writing "
                        f"0x{want:08X}: the drive does not take its watchdog")
    if option != ABORT_QUICK_STOP:
        problems.append(f"{who}: 0x6007 (abort connection option) reads {option} after writing 3 (quick stop)")
    rated = config["rated_torque_mNm"]
    if rated_mnm is not None and rated is not None and rated != rated_mnm:
        problems.append(f"{who}: 0x6076 (motor rated torque) is {rated} mNm on the drive, the profile's "
                        f"driver.params.rated_torque_mNm is {rated_mnm}")
    return config, problems


FACTORY_FIELDS = ("rated_torque_mNm", *IDENTITY_FIELDS, "timeout_s", "abort_connection_option")


def factory_config(motor_config: Any, n: int) -> dict[str, list]:
    """emulator.motor_config for emulated drives, by the `motors` record's names: rated_torque_mNm
    (0x6076), vendor_id, product_code, revision, serial (0x1018), timeout_s (0x1016 on the host's
    heartbeat) and abort_connection_option (0x6007); one value, or one per joint."""
    factory = {}
    for key, value in motor_config.items():
        if key not in FACTORY_FIELDS:
            raise DriverError(f"emulator.motor_config.{key}: no such field of a CiA 402 drive (known: "
                              f"{', '.join(FACTORY_FIELDS)})")
        values = list(value) if isinstance(value, (list, tuple)) else [value] * n
        if len(values) != n:
            raise DriverError(f"emulator.motor_config.{key}: expected one value or a list of {n} (got {value!r})")
        factory[key] = values
    return factory


class Consumer:
    """One emulated drive's heartbeat consumer: what 0x1016 and 0x6007 hold."""

    def __init__(self, host_node_id: int, time_ms: int = 0, option: int = ABORT_NONE):
        self.host_node_id, self.producer, self.time_ms, self.option = host_node_id, host_node_id, time_ms, option

    def write(self, index: int, value: int) -> None:
        if index == CONSUMER_HEARTBEAT:
            self.producer, self.time_ms = parse_consumer(value)
        elif index == ABORT_CONNECTION:
            self.option = value

    def watchdog_s(self) -> float | None:
        """The watchdog the drive keeps: a consumer time on the host's heartbeat and an action on its loss."""
        if self.time_ms and self.producer == self.host_node_id and self.option in (
                ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP):
            return self.time_ms / 1000
        return None
