"""Live view: a run served over the Foxglove WebSocket protocol while it happens (`hilctl run --live`).

The topics, schemas and encodings are the log's (hilctl.log): a viewer decodes `/hil/cycle` with the same
`hilctl.Cycle` descriptor, and its timestamps are the log's log_time. The Foxglove SDK runs the server
(its own threads, in compiled code: the handshake, subscriptions, each viewer's queue). The control thread
only counts cycles and, for one cycle in `every`, copies the row into a queue: no encoding, no socket, no
lock. A thread of this module takes the queue every POLL_S, encodes the cycles (a few one by one, more as
one block) and hands them to the SDK, which drops the oldest messages of a viewer that cannot keep up
(message_backlog_size) and sends nothing when nobody is subscribed.
"""

from __future__ import annotations

import ipaddress
import math
import queue
import threading
import time

import numpy as np
import orjson

from hilctl import seams
from hilctl.cycle_codec import MESSAGE_NAME, CycleLayout, file_descriptor_set
from hilctl.errors import HilctlError
from hilctl.log_format import (
    CYCLE_TOPIC,
    EVENT_SCHEMA,
    EVENT_TOPIC,
    EXTRA_CHANNELS,
    FRAMES_TOPIC,
    TIMING_TOPIC,
    log_time,
    message_record,
)

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765  # 8765: what Foxglove's "open connection" offers first
DEFAULT_ADDRESS = f"{DEFAULT_HOST}:{DEFAULT_PORT}"
DEFAULT_RATE_HZ = 100.0
POLL_S = 0.02  # the sender's poll (as the log writer's in simulation): waking a blocked get() would cost the
# control thread a few µs a put, and each poll has a fixed cost (≈ 0.1 ms measured on a busy machine)
# Up to this many cycles a poll are encoded one by one (≈ 8 µs each on a busy machine), more in one block
# (≈ 80 µs of set-up, then little a cycle): 2 a poll at the default rate, 20 when every cycle of 1 kHz goes.
FEW = 8
# A viewer that stopped reading (its socket full) holds the SDK's stop until the connection times out, ≈ 40 s
# later: hilctl waits this long for it, then exits regardless (the log is closed by then).
STOP_WAIT_S = 2.0
# The SDK's stop drops what is still in a viewer's queue (its poller sends Close at once), and nothing in the
# protocol acknowledges a message: with a viewer subscribed, the last messages (the stop event) get this long
# to go out first. Sending them takes microseconds; the margin is for a machine that deschedules us.
LINGER_S = 0.5
BACKLOG = 2048  # messages queued per viewer before the SDK drops that viewer's oldest


def parse_address(text: str) -> tuple[str, int]:
    """`PORT` or `HOST:PORT` (an IPv6 host in brackets, `[::1]:8765`); the host defaults to loopback."""
    what = f"--live {text!r}"
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]") if host.startswith("[") and host.endswith("]") else host
    try:
        port = int(port_text)
    except ValueError:
        raise HilctlError(f"{what}: the port must be a number (e.g. 8765 or 127.0.0.1:8765)") from None
    if not 0 <= port <= 65535:
        raise HilctlError(f"{what}: port {port} is outside 0..65535")
    if not host or any(c.isspace() for c in host):
        raise HilctlError(f"{what}: no host before the ':' (e.g. 127.0.0.1:8765)")
    return host, port


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def decimation(rate_hz: float, live_rate_hz: float) -> int:
    """One cycle in this many goes to the viewers: the loop's rate over the one asked for, at least 1."""
    if not (math.isfinite(live_rate_hz) and live_rate_hz > 0):
        raise HilctlError(f"--live-rate {live_rate_hz}: must be a positive number of messages a second")
    return max(1, round(rate_hz / live_rate_hz))


def _subscriptions():
    """A ServerListener of the SDK's (its other callbacks are no-ops) that notes when a viewer subscribes to
    /hil/cycle (for --live-wait). Made on demand: the SDK is imported only when a live view is served."""
    from foxglove.websocket import ServerListener

    class Subscriptions(ServerListener):
        def __init__(self) -> None:
            self.cycle_watched = threading.Event()

        def on_subscribe(self, client, channel) -> None:
            if channel.topic == CYCLE_TOPIC:
                self.cycle_watched.set()

    return Subscriptions()


class LiveServer:
    """One server for a whole `hilctl run` (every strategy of the profile in turn), its channels those of
    the runs' logs: fields and joints of /hil/cycle, the extra topics (/hil/timing, /can/frames,
    /monitor/joints). fields None: no /hil/cycle (`hilctl monitor --live`, which runs no cycle)."""

    def __init__(self, host: str, port: int, fields: tuple[str, ...] | None, n_joints: int,
                 extra_topics: tuple[str, ...], every: int = 1):
        import foxglove

        self.every = int(every)
        self._layout = None if fields is None else CycleLayout(fields, n_joints)
        self._context = foxglove.Context()  # not the SDK's global one: nothing else logs into this server

        def channel(topic, name, encoding, data, message_encoding, metadata=None):
            schema = foxglove.Schema(name=name, encoding=encoding, data=data)
            return foxglove.Channel(topic, schema=schema, message_encoding=message_encoding, context=self._context,
                                    metadata=metadata)

        self._channels = {EVENT_TOPIC: channel(EVENT_TOPIC, "hilctl.Event", "jsonschema", EVENT_SCHEMA, "json")}
        if fields is not None:
            self._channels[CYCLE_TOPIC] = channel(CYCLE_TOPIC, MESSAGE_NAME, "protobuf", file_descriptor_set(),
                                                  "protobuf", {"fields": ",".join(fields), "joints": str(n_joints)})
        for topic in extra_topics:
            name, data = EXTRA_CHANNELS[topic]
            self._channels[topic] = channel(topic, name, "jsonschema", data, "json")
        self._listener = _subscriptions()
        try:
            self._server = foxglove.start_server(name="hilctl", host=host, port=port, context=self._context,
                                                 server_listener=self._listener, message_backlog_size=BACKLOG)
        except RuntimeError as exc:  # the SDK's FoxgloveError: a port taken, a host that does not resolve
            why = str(exc).removeprefix("FoxgloveError: ")
            raise HilctlError(f"--live {host}:{port}: cannot serve the live view: {why}") from None
        self.host, self.port = host, self._server.port
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self.sent = 0  # /hil/cycle messages handed to the SDK (with at least one viewer subscribed)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hilctl-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def publish(self, topic: str, log_time_ns: int, payload: dict) -> None:
        """A message on a JSON topic, sent by the server's thread; never blocks."""
        self._queue.put((topic, log_time_ns, payload))

    def tee(self, log: seams.Log) -> LiveLog:
        served = None if self._layout is None else self._layout.fields
        if tuple(log.fields) != served:
            raise HilctlError(f"the live view serves {CYCLE_TOPIC} with fields {served}, but this run logs "
                              f"{tuple(log.fields)}")
        return LiveLog(log, self)

    def wait_for_viewer(self, poll_s: float = 0.1) -> None:
        """Until a viewer subscribes to /hil/cycle; a Ctrl-C ends the wait (short waits: the main thread
        takes signals between them)."""
        while not self._listener.cycle_watched.wait(poll_s):
            pass

    def sender_thread(self) -> int | None:
        """The sender thread's identity (bench/live_cost.py reads its CPU clock)."""
        return self._thread.ident

    def _run(self) -> None:
        channels, get = self._channels, self._queue.get_nowait
        while True:
            stopping = self._stop.is_set()  # read before draining: what was queued before close() goes out
            cycles = []
            while True:
                try:
                    item = get()
                except queue.Empty:
                    break
                if item[0] is None:  # a row: (None, the log's start_ns, k, t, values)
                    cycles.append(item)
                    continue
                self._send_cycles(cycles)
                cycles = []
                topic, ns, payload = item
                channels[topic].log(orjson.dumps(payload), log_time=ns)
            self._send_cycles(cycles)
            if stopping:
                return
            time.sleep(POLL_S)

    def _send_cycles(self, cycles: list) -> None:
        if not cycles:
            return
        channel = self._channels[CYCLE_TOPIC]
        if not channel.has_sinks():  # nobody watching: no encoding either
            return
        if len(cycles) <= FEW:
            payloads = [self._layout.encode_one(k, t, values) for _, _, k, t, values in cycles]
        else:
            k = np.fromiter((c[2] for c in cycles), np.int64, len(cycles))
            t = np.fromiter((c[3] for c in cycles), np.float64, len(cycles))
            payloads = [p.tobytes() for p in self._layout.encode_block(k, t, np.stack([c[4] for c in cycles]))]
        for (_, start_ns, _, t, _), payload in zip(cycles, payloads, strict=True):
            channel.log(payload, log_time=log_time(start_ns, t))
        self.sent += len(cycles)

    def close(self) -> None:
        """Sends what is queued, then stops the server (viewers see the connection close)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        if any(channel.has_sinks() for channel in self._channels.values()):
            time.sleep(LINGER_S)
        stopping = threading.Thread(target=self._server.stop, name="hilctl-live-stop", daemon=True)
        stopping.start()
        stopping.join(STOP_WAIT_S)


class LiveLog:
    """The run's log as the loop sees it: every call goes to the log, and a decimated copy to the viewers.

    Cycles: one in `every` (counted in cycles run, not cycle indices, which skip on a missed period),
    the row as logged. /hil/timing: the record of each cycle sent. /can/frames: the frames of the cycle
    after each one sent (the next exchange). Events: all of them."""

    def __init__(self, log: seams.Log, server: LiveServer):
        # The server's queue itself for the rows: write_cycle runs on the control thread, each cycle.
        self._log, self._server, self._queue, self._every = log, server, server._queue, server.every
        self._start_ns = log.start_ns
        self._countdown = 1  # the first cycle goes out
        self._sampled = False  # the cycle just written went out: its timing record and the next exchange follow
        self.fields = log.fields

    @property
    def failed(self):
        return self._log.failed

    def write_cycle(self, k: int, t: float, values: np.ndarray) -> None:
        self._log.write_cycle(k, t, values)
        self._sampled = False
        self._countdown -= 1
        if self._countdown == 0:
            self._countdown, self._sampled = self._every, True
            self._queue.put((None, self._start_ns, k, t, np.array(values, dtype=np.float64)))

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None:
        self._log.event(t, kind, reason, detail)
        payload = {"t": float(t), "kind": kind, "reason": str(reason), "detail": str(detail)}
        self._server.publish(EVENT_TOPIC, log_time(self._start_ns, t), payload)

    def record(self, topic: str, t: float, payload: dict) -> None:
        self._log.record(topic, t, payload)
        if self._sampled or topic not in (TIMING_TOPIC, FRAMES_TOPIC):
            self._server.publish(topic, log_time(self._start_ns, t), payload)

    def frame(self, t: float, direction: str, msg) -> None:
        self._log.frame(t, direction, msg)
        if self._sampled:
            self._server.publish(FRAMES_TOPIC, log_time(self._start_ns, t), message_record(t, direction, msg))

    def __getattr__(self, name):  # the rest of the log's interface (close, writer_thread, dropped, …)
        return getattr(self._log, name)
