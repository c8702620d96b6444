"""The arm on a CAN bus: a driver (pure codec) and a transport (python-can I/O).

One batched exchange per cycle: send every command, then collect the expected replies until a
deadline. A missing, late or malformed reply is counted and typed, never a silent stale value: the
plant returns the last good value for such a joint and says so, and supervision decides when too
many cycles without fresh feedback make a fault.
"""

from __future__ import annotations

import errno
import logging
import math
import queue
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from hilctl.driver import DecodeError, Driver, JointState, fd_frame_bits
from hilctl.errors import HilctlError, SafetyFault
from hilctl.lockstep import LockstepBus

FrameSink = Callable[[float, str, can.Message], None]  # (t, "tx"/"rx", frame)

# ENOBUFS (a full qdisc) comes back at once whatever the send timeout: retry a few times, briefly.
SEND_RETRIES = 5
SEND_BACKOFF_S = 50e-6

# SocketCAN drops what does not fit a socket's receive buffer (vcan has no flow control at all): the
# default ~200 kB holds a few hundred frames, too few for a reader that falls behind during a burst.
RECEIVE_BUFFER_BYTES = 4 << 20
_SO_RCVBUFFORCE = 33  # Linux; past net.core.rmem_max, needs CAP_NET_ADMIN (else SO_RCVBUF, capped)


class BusError(HilctlError):
    """The CAN interface cannot be opened or refuses to send."""


class FrameFormatMismatch(BusError):
    """A joint answers in classic frames on a CAN FD bus, or in FD frames on a classic one: its motor is
    configured for the other. Named at once, rather than waited out as missing replies."""


@dataclass
class ReplyCounts:
    """Per-run counts of what went wrong with replies, by type."""

    missing: int = 0  # expected but not there by the deadline
    late: int = 0  # a second reply for a joint in one cycle (the previous cycle's, arriving late)
    malformed: int = 0  # from the arm's IDs but undecodable
    foreign: int = 0  # frames that are not this arm's replies
    send_retries: int = 0  # ENOBUFS / buffer-full back-offs
    received: int = 0
    expected: int = 0

    @property
    def success_rate(self) -> float:
        return (self.expected - self.missing) / self.expected if self.expected else 1.0


def open_bus(interface: str, channel: str, bitrate: int, filters: list[dict] | None = None, fd: bool = False,
             data_bitrate: int | None = None, **options) -> can.BusABC:
    """A python-can bus; `options` are the interface's own (socketcand: host, port). fd: the bus carries
    CAN FD frames (SocketCAN sockets take them in either way, so that a motor answering in the other
    format is seen and named)."""
    kwargs = {"interface": interface, "channel": channel, "can_filters": filters, "ignore_config": True, **options}
    if interface == "socketcand":
        if fd:
            raise BusError(f"cannot open CAN bus socketcand:{channel} for CAN FD: python-can's socketcand client "
                           "carries classic frames only (use socketcan, or --emulate)")
        kwargs["tcp_tune"] = True  # TCP_NODELAY: a frame is sent at once, not batched by Nagle
        logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)  # a warning per connect retry
    if interface == "socketcan":
        kwargs["fd"] = True
        if fd:
            _require_fd_mtu(channel)
    elif interface not in ("virtual", UNIX_INTERFACE):  # socketcan's bit rates are set with `ip link`
        kwargs["bitrate"] = bitrate
        if fd:
            kwargs.update(fd=True, data_bitrate=data_bitrate or bitrate)
    try:
        if interface == "socketcand":
            from hilctl.socketcand import SocketcandClientBus

            del kwargs["interface"], kwargs["ignore_config"]
            bus = SocketcandClientBus(**kwargs)
        else:
            bus = can.Bus(**kwargs)
    except NotImplementedError:  # python-can's answer to an interface name it does not know
        known = ", ".join(sorted(getattr(can, "VALID_INTERFACES", ())))
        raise BusError(f"cannot open CAN bus {interface}:{channel}: python-can has no interface {interface!r}"
                       + (f" (known: {known})" if known else "")) from None
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        hint = ""
        if isinstance(exc, OSError) and exc.errno == errno.EAFNOSUPPORT:
            hint = " (this kernel has no CAN support: use --emulate, or the virtual interface)"
        elif isinstance(exc, OSError) and exc.errno == errno.ENODEV:
            hint = f" (no interface {channel}: see the README's bring-up section)"
        raise BusError(f"cannot open CAN bus {interface}:{channel}: {exc}{hint}") from None
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        _enlarge_receive_buffer(sock)
    return bus


UNIX_INTERFACE = "hilctl-unix"  # hilctl's own python-can interface (hilctl.unixcan)
CANFD_MTU = 72


def interface_mtu(channel: str) -> int | None:
    try:
        return int(Path(f"/sys/class/net/{channel}/mtu").read_text())
    except (OSError, ValueError):
        return None


def _require_fd_mtu(channel: str) -> None:
    """A SocketCAN interface in classic mode (MTU 16) refuses every FD frame: say so before the first."""
    mtu = interface_mtu(channel)
    if mtu is not None and mtu < CANFD_MTU:
        raise BusError(f"cannot open CAN bus socketcan:{channel} for CAN FD (bus.fd: true): its MTU is {mtu}, "
                       f"not {CANFD_MTU}; bring it up in FD mode (vcan: ip link set {channel} mtu {CANFD_MTU}; "
                       f"can: ip link set {channel} type can bitrate … dbitrate … fd on)")


def _enlarge_receive_buffer(sock: socket.socket) -> None:
    for option in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, RECEIVE_BUFFER_BYTES)
            return
        except OSError:
            continue


class CanTransport:
    """python-can I/O for one bus: sends with bounded back-off, and the batched collect the loop and the
    drivers use.

    Who reads the bus: the loop's own thread, inside collect (no reader thread: a reply is taken as soon
    as it arrives, without a hand-over between threads that share one GIL); once a canopen network is on
    the bus, a reader thread (python-can's Notifier) that feeds both it and a queue; in lockstep, the
    emulated arm itself, inside send() and the waits (hilctl.lockstep)."""

    def __init__(self, bus: can.BusABC, sink: FrameSink | None = None, fd: bool = False, brs: bool = False):
        self.bus, self.sink = bus, sink
        self.fd, self.brs = fd, fd and brs  # the frame format commands go out in, and replies must come in
        self.mismatch: str | None = None  # the first reply in the other format, in words
        self.counts = ReplyCounts()
        self._rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._network = None
        self._listeners = [self._rx.put]
        self._listener = _SafeListener(self._listeners)
        self.notifier: can.Notifier | None = None
        self._lockstep = isinstance(bus, LockstepBus)
        if self._lockstep:
            self.clock = bus.time
            bus.listener = self._listener
        else:
            self.clock = time.monotonic
        self.t0 = self.clock()
        self._closed = False

    def now(self) -> float:
        return self.clock() - self.t0

    def start_reader(self) -> None:
        """From now on a reader thread takes every frame, for the queue and any other listener."""
        if self.notifier is None and not self._lockstep:
            self.notifier = can.Notifier(self.bus, [self._listener], timeout=0.05)

    def reader_threads(self) -> tuple[int, ...]:
        """Native ids of the threads that read the bus besides the loop's (for real-time priority)."""
        readers = getattr(self.notifier, "_readers", [])
        return tuple(t.native_id for t in readers if getattr(t, "native_id", None))

    def _next(self, deadline: float) -> can.Message | None:
        """The next received frame: one already there, else the first to arrive by `deadline` (of
        self.clock), else None."""
        if self._lockstep or self.notifier is not None:
            try:
                return self._rx.get_nowait()
            except queue.Empty:
                pass
            if self._lockstep:
                self.bus.wait(deadline)
                return None if self._rx.empty() else self._rx.get_nowait()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                return self._rx.get(timeout=remaining)
            except queue.Empty:
                return None
        try:
            return self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
        except can.CanError as exc:
            raise BusError(f"CAN receive failed: {exc}") from None

    def send(self, frames: list[can.Message]) -> None:
        if self.fd:  # the drivers build classic frames: the same payloads go out as FD frames
            for msg in frames:
                msg.is_fd, msg.bitrate_switch = True, self.brs
        send_batch = getattr(self.bus, "send_batch", None)
        if send_batch is not None and len(frames) > 1:
            try:
                send_batch(frames)
            except (OSError, can.CanError) as exc:
                raise BusError(f"CAN send failed: {exc}") from None
            if self.sink is not None:
                for msg in frames:
                    self.sink(self.now(), "tx", msg)
            return
        for msg in frames:
            for attempt in range(SEND_RETRIES + 1):
                try:
                    self.bus.send(msg, timeout=0.001)
                    break
                except can.CanError as exc:
                    if attempt == SEND_RETRIES:
                        raise BusError(f"CAN send failed after {SEND_RETRIES} retries: {exc}") from None
                    self.counts.send_retries += 1
                    time.sleep(SEND_BACKOFF_S * 2**attempt)
            if self.sink is not None:
                self.sink(self.now(), "tx", msg)

    def _take(self, msg: can.Message, driver: Driver) -> tuple[int, JointState] | None:
        """Log a received frame and decode it; malformed and foreign frames are counted, not returned."""
        if self.sink is not None:
            self.sink(self.now(), "rx", msg)
        try:
            decoded = driver.decode(msg)
        except DecodeError:
            self.counts.malformed += 1
            return None
        if decoded is None:
            self.counts.foreign += 1
        elif msg.is_fd != self.fd and self.mismatch is None:
            # Taken all the same (an FD controller reads classic frames): the stop sequence must still be
            # answered. The first one is kept, for check_format() to name.
            self.mismatch = _mismatch(decoded[0], msg, self.fd)
        return decoded

    def check_format(self) -> None:
        """Raises FrameFormatMismatch once any of the arm's replies came in the other frame format."""
        if self.mismatch is not None:
            raise FrameFormatMismatch(self.mismatch)

    def collect(self, driver: Driver, expected: int, timeout_s: float) -> dict[int, JointState]:
        """Replies until `expected` joints have answered or the deadline passes (whichever first)."""
        deadline = self.clock() + timeout_s
        states: dict[int, JointState] = {}
        counts = self.counts
        while len(states) < expected:
            msg = self._next(deadline)
            if msg is None:
                break
            decoded = self._take(msg, driver)
            if decoded is None:
                continue
            joint, state = decoded
            if joint in states:
                counts.late += 1
                if states[joint].fault and not state.fault:  # a fault (an EMCY) is not overwritten
                    state.fault = states[joint].fault
            states[joint] = state
            counts.received += 1
        return states

    def discard_stale(self, driver: Driver) -> int:
        """Drop what arrived after the last collect's deadline: replies to an earlier command must never
        pass for replies to the next one. Returns how many of them were this arm's replies."""
        stale = 0
        while (msg := self._next(self.clock())) is not None:
            stale += self._take(msg, driver) is not None
        return stale

    def send_periodic(self, msg: can.Message, period_s: float):
        """A frame sent every period_s until the task's stop() or the bus's shutdown: in the kernel where
        the interface can (SocketCAN's broadcast manager: it stops when this process does, however it
        ends), else from a thread of python-can's."""
        try:
            return self.bus.send_periodic(msg, period_s)
        except (OSError, can.CanError) as exc:
            raise BusError(f"cannot send a periodic frame (0x{msg.arbitration_id:03X}): {exc}") from None

    def canopen_network(self):
        """A canopen Network on this bus, sharing this transport's reader thread (one Notifier per bus)."""
        if self._network is None:
            import canopen

            network = canopen.Network(self.bus)
            self._listeners.extend(network.listeners)
            self.start_reader()
            network.notifier = self.notifier
            self._network = network
        return self._network

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.notifier is not None:
            self.notifier.stop(timeout=1.0)
        self.bus.shutdown()


def _mismatch(joint: int, msg: can.Message, bus_fd: bool) -> str:
    if bus_fd:
        got, bus, motor = "a classic CAN", "a CAN FD bus (bus.fd: true)", "not configured for CAN FD"
    else:
        got, bus, motor = "a CAN FD", "a classic bus (bus.fd: false)", "configured for CAN FD"
    return (f"joint {joint + 1} answered in {got} frame (ID 0x{msg.arbitration_id:03X}) on {bus}: its motor is "
            f"{motor}; set the motor's CAN bit rate (Damiao: register 35) to the bus's, or bus.fd to the motor's")


class _SafeListener(can.Listener):
    """Calls each listener in turn; an exception in one never kills python-can's reader thread."""

    def __init__(self, listeners: list):
        self.listeners = listeners
        self.errors = 0

    def on_message_received(self, msg: can.Message) -> None:
        for listener in list(self.listeners):
            try:
                if isinstance(listener, can.Listener):
                    listener.on_message_received(msg)
                else:
                    listener(msg)
            except Exception:  # noqa: BLE001 - counted; reception must go on
                self.errors += 1

    def on_error(self, exc: Exception) -> None:
        self.errors += 1


class CanPlant:
    """The physical (or emulated) arm behind a driver, for the loop: start, exchange, stop."""

    has_truth = False
    torque_lag = 2  # measured_under is the command two cycles before: replies lag one command (hilctl.replay)

    def __init__(self, driver: Driver, transport: CanTransport, reply_timeout_s: float,
                 max_send_gap_s: float = math.inf):
        """max_send_gap_s: the longest time between two cycles' commands; a cycle's command later than that
        after the last one is not sent (a stall after the loop's own check at the top of the cycle)."""
        self.driver, self.transport = driver, transport
        self.reply_timeout_s = reply_timeout_s
        self.max_send_gap_s = max_send_gap_s
        self._sent_at = math.inf  # when the last cycle's command (or the bring-up) went out
        self.n = driver.n
        self.q = np.full(self.n, np.nan)
        self.fresh = np.zeros(self.n, bool)
        self.stale_cycles = np.zeros(self.n, int)
        self.faults: dict[int, str] = {}
        self.started = False
        self._stopped = False
        self._sent = np.zeros(self.n)  # the command of the last exchange
        self.measured_under = np.zeros(self.n)  # what the state in the latest replies evolved under
        self.bus_voltage: dict[int, tuple[float, float]] = {}  # joint → (lowest, highest) V reported

    def _absorb(self, states: dict[int, JointState]) -> None:
        self.fresh[:] = False
        self.faults = {}
        for joint, state in states.items():
            if state.fault:
                self.faults[joint] = state.fault
            if state.bus_voltage is not None:
                lo, hi = self.bus_voltage.get(joint, (state.bus_voltage, state.bus_voltage))
                self.bus_voltage[joint] = (min(lo, state.bus_voltage), max(hi, state.bus_voltage))
            if not np.isfinite(state.q):  # e.g. an EMCY: a fault without a position, not a reading
                continue
            self.q[joint] = state.q
            self.fresh[joint] = True
        self.stale_cycles[self.fresh] = 0
        self.stale_cycles[~self.fresh] += 1

    def start(self) -> np.ndarray:
        """Enable torque (zero command) and return the measured pose; the loop starts from it."""
        self.started = True  # from the first enable frame on, stop() must disable
        states = self.driver.bring_up(self.transport)
        self.transport.check_format()  # the loop's stop() then disables, every reply taken
        self._absorb(states)
        self.transport.discard_stale(self.driver)
        self.transport.t0 = self._sent_at = self.transport.clock()  # /can/frames on the cycles' time base
        return self.q.copy()

    def exchange(self, tau: np.ndarray) -> np.ndarray:
        cycle = self.driver.cycle(tau)
        self.transport.counts.late += self.transport.discard_stale(self.driver)
        # A reply carries the state from before the command it answers: this exchange's replies show
        # the arm under the previous command.
        self.measured_under, self._sent = self._sent, np.array(tau, float)
        # The loop checked for a stall when the cycle began; one that struck since (a SIGSTOP, a frozen
        # machine) would send a command computed before it. Checked as late as can be, just before the send.
        now = self.transport.clock()
        if now - self._sent_at > self.max_send_gap_s:
            raise SafetyFault(f"the loop stalled: {(now - self._sent_at) * 1e3:.0f} ms since the last command "
                              f"(at most {self.max_send_gap_s * 1e3:.0f} ms); the command computed before it is "
                              "not sent")
        self._sent_at = now
        self.transport.send(cycle.frames)
        states = self.transport.collect(self.driver, cycle.expected, self.reply_timeout_s)
        self.transport.counts.expected += cycle.expected
        self.transport.counts.missing += cycle.expected - len(states)
        self.transport.check_format()
        self._absorb(states)
        return self.q.copy()

    def truth(self) -> np.ndarray:
        """An arm's true state is unknown (has_truth False: never asked); an emulated one's is
        canrun.EmulatedCanPlant's."""
        raise HilctlError("an arm on a bus has no ground truth")

    def stop(self) -> None:
        """Zero torque, then disable: on a fault, at the end, on Ctrl-C. Idempotent; an error in the
        sequence is kept to the end of it (the loop holds signals meanwhile)."""
        if self._stopped or not self.started:
            self._stopped = True
            return
        self._stopped = True
        try:
            self.driver.shut_down(self.transport)
        except Exception:  # noqa: BLE001 - shut_down must not raise; it has done what it could
            pass


# --- bus capacity ----------------------------------------------------------------------------------

def fd_frame_time_s(n_bytes: int, bitrate: int, data_bitrate: int, brs: bool = True, worst_case: bool = True) -> float:
    """Seconds one CAN FD frame of `n_bytes` occupies the bus: the arbitration phase at the nominal
    `bitrate`, the data phase at `data_bitrate` (at the nominal rate too without bit-rate switching)."""
    nominal, data = fd_frame_bits(n_bytes, worst_case)
    return nominal / bitrate + data / (data_bitrate if brs else bitrate)


def max_rate_hz(cycle_s: float, max_load: float) -> int:
    """The highest whole rate (Hz) whose load stays within max_load."""
    return math.floor(max_load / cycle_s + 1e-9)


def check_bus_load(cycle_s: float, rate_hz: float, max_load: float, where: str, bus: str, cost: str,
                   remedy: str) -> float:
    """The bus load of a profile (0..1): `cycle_s` seconds of frames a cycle at `rate_hz`; refuses a rate
    the bus cannot carry, saying what would fit. bus, cost, remedy: words for the refusal."""
    load = cycle_s * rate_hz
    if load > max_load:
        raise HilctlError(
            f"{where}: {rate_hz:g} Hz needs {load:.0%} of {bus} ({cost}, worst-case stuffing) over the "
            f"{max_load:.0%} allowed; at most {max_rate_hz(cycle_s, max_load)} Hz fits — lower rate_hz, {remedy}")
    return load
