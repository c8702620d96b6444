"""The run log's format, a contract with every reader: its topics, the JSON schemas of its JSON topics,
the metadata names, and the timestamps. log_time = publish_time = start_ns + round(t * 1e9), start_ns
being the wall clock when the log was opened; `/hil/cycle` is protobuf `hilctl.Cycle` (cycle_codec)."""

from __future__ import annotations

import math
import zlib

import orjson

CYCLE_TOPIC, EVENT_TOPIC, METADATA_NAME = "/hil/cycle", "/hil/events", "hilctl"
EVENT_KINDS = ("start", "stop", "fault", "info")

def _schema(title: str, description: str, props: dict) -> bytes:
    head = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description}
    return orjson.dumps({**head, "type": "object", "properties": props, "required": list(props)})


EVENT_SCHEMA = _schema(
    "hilctl.Event",
    "A run event: start, stop, fault or info.",
    {
        "t": {"type": "number", "description": "time since start of the run [s]"},
        "kind": {"type": "string", "enum": list(EVENT_KINDS), "description": "event kind"},
        "reason": {"type": "string", "description": "short reason"},
        "detail": {"type": "string", "description": "free text for people"},
    },
)


TIMING_TOPIC, FRAMES_TOPIC = "/hil/timing", "/can/frames"
TIMING_FIELDS = {
    "k": ("integer", "cycle index"),
    "t": ("number", "scheduled time of the cycle since start [s]"),
    "lateness": ("number", "how late the cycle started after its deadline [s]"),
    "read": ("number", "time in the plant exchange (send commands, collect replies) [s]"),
    "observe": ("number", "time in the observer [s]"),
    "control": ("number", "time in the controller [s]"),
    "shape": ("number", "time in supervision and command shaping [s]"),
    "write": ("number", "time handing the cycle to the log writer [s]"),
    "missed": ("integer", "periods skipped before this cycle because a deadline was missed"),
}
TIMING_SCHEMA = _schema("hilctl.Timing", "Real-time loop timing of one control cycle.", {
    name: {"type": kind, "description": desc} for name, (kind, desc) in TIMING_FIELDS.items()})
FRAME_SCHEMA = _schema("hilctl.CanFrame", "One raw CAN frame, as sent or received.", {
    "t": {"type": "number", "description": "time since start of the run [s]"},
    "dir": {"type": "string", "enum": ["tx", "rx"], "description": "tx: sent by hilctl; rx: received"},
    "id": {"type": "integer", "description": "arbitration ID"},
    "extended": {"type": "boolean", "description": "29-bit ID"},
    "dlc": {"type": "integer", "description": "data length code"},
    "data": {"type": "string", "description": "data bytes, hex"},
    "fd": {"type": "boolean", "description": "a CAN FD frame"},
    "brs": {"type": "boolean", "description": "CAN FD: its data phase at the data bit rate (bit-rate switch)"},
    "rx_timestamp": {"type": "number", "description": "rx only, where the interface gives one: its receive "
                                                      "timestamp (SocketCAN: the kernel's), epoch seconds"},
})


def frame_record(t: float, direction: str, arbitration_id: int, extended: bool, dlc: int, data: bytes, fd: bool,
                 brs: bool, rx_timestamp: float) -> dict:
    """/can/frames: `t` is when hilctl read or sent the frame; a received frame also carries the
    interface's own receive timestamp where it gives one (SocketCAN: the kernel's; 0: none)."""
    record = {"t": t, "dir": direction, "id": arbitration_id, "extended": extended, "dlc": dlc, "data": data.hex(),
              "fd": fd, "brs": brs}
    if direction == "rx" and rx_timestamp:
        record["rx_timestamp"] = rx_timestamp
    return record


def message_record(t: float, direction: str, msg) -> dict:
    """frame_record of a python-can Message."""
    return frame_record(t, direction, msg.arbitration_id, msg.is_extended_id, msg.dlc, bytes(msg.data), msg.is_fd,
                        msg.bitrate_switch, msg.timestamp or 0.0)


MONITOR_TOPIC = "/monitor/joints"
_PER_JOINT = {"type": "array", "items": {"type": ["number", "null"]}}
MONITOR_SCHEMA = _schema("hilctl.MonitorSample", "Every joint's state as `hilctl monitor` read it, torque off; "
                         "null for a joint that did not answer.", {
    "t": {"type": "number", "description": "time since the monitor started [s]"},
    "q": {**_PER_JOINT, "description": "position per joint [rad]"},
    "v": {**_PER_JOINT, "description": "velocity per joint [rad/s]"},
    "tau": {**_PER_JOINT, "description": "torque per joint [N·m]"},
    "temperatures": {"type": "array", "items": {"type": "array", "items": {"type": "number"}},
                     "description": "per joint, whatever temperatures its protocol reports [°C]"},
    "status": {"type": "array", "items": {"type": ["integer", "null"]}, "description": "the protocol's raw status"},
    "fault": {"type": "array", "items": {"type": ["string", "null"]}, "description": "the motor's fault, or null"},
})
EXTRA_CHANNELS = {TIMING_TOPIC: ("hilctl.Timing", TIMING_SCHEMA), FRAMES_TOPIC: ("hilctl.CanFrame", FRAME_SCHEMA),
                  MONITOR_TOPIC: ("hilctl.MonitorSample", MONITOR_SCHEMA)}


# Metadata: how many logged cycles before a cycle the torque its observer update took was applied
# (tau_applied); 1 in simulation, 2 on a bus, whose replies carry the state from before their command.
TORQUE_LAG = "observer_torque_lag"
METADATA_CRC = "metadata_crc32"  # MCAP's metadata records have no CRC: a flipped bit would change the profile


def metadata_crc(metadata: dict[str, str]) -> str:
    return f"{zlib.crc32(orjson.dumps(metadata, option=orjson.OPT_SORT_KEYS)):08x}"


def log_time(start_ns: int, t: float) -> int:
    """A message's log time: the run's start plus t; a NaN/inf t must not kill the log, so it gets the start."""
    return start_ns + round(t * 1e9) if math.isfinite(t) else start_ns


def os_reason(exc: BaseException) -> str:
    """Why a log could not be written or read, in a few words: the system's reason for an OSError."""
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
