"""An emulated arm on a CAN bus: the device side of a driver, backed by the simulated arm.

It behaves like the hardware: a reply carries the state from before the command it answers, a motor
whose own watchdog is set (Damiao TIMEOUT, a CiA 402 drive's consumer heartbeat time: the device side
sets it when the host writes it; the factory default is no watchdog, as real motors ship) disables
itself when it stops hearing the host for that long, disabled joints hold still (brakes), and faults
can be injected: a joint stops replying, replies with the wrong length or on the
wrong ID, a motor raises a fault flag, replies come late, the whole arm dies.

Time is injected. Served on a bus (`serve`), the arm runs on the wall clock in one thread that answers
frames and integrates the physics between them — in a process of its own for `--emulate` and `hilctl
emulate` (hilctl.emulator_process), so that the host's loop and the arm never wait for each other's
interpreter. In lockstep (hilctl.lockstep) the same arm and server run inside the host's exchange on a
stepped clock, so that what a test checks cannot depend on the machine's speed.
"""

from __future__ import annotations

import gc
import heapq
import itertools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from hilctl.driver import Device, Driver
from hilctl.plants.sim import SimPlant

MAX_CATCH_UP_STEPS = 20  # physics this far behind the clock skips ahead instead of bursting


@dataclass
class InjectedFaults:
    """Faults the emulated arm produces, each from a time (s since the emulator started)."""

    silent: dict[int, float] = field(default_factory=dict)  # joint -> stops replying from t
    malformed: dict[int, float] = field(default_factory=dict)  # joint -> replies one byte short from t
    wrong_id: dict[int, float] = field(default_factory=dict)  # joint -> replies on arbitration ID + 1 from t
    motor_fault: dict[int, tuple[float, str]] = field(default_factory=dict)  # joint -> (t, fault name)
    late_from_s: float | None = None  # replies held back by late_s from this time on
    late_s: float = 0.0
    die_at_s: float | None = None  # the whole emulator stops answering (a dead arm or bus)


@dataclass(frozen=True)
class WatchdogTrip:
    """A motor disabled by its own watchdog: `silence_s` after it last heard the host (on the arm's
    physics clock, so at most one physics step past `timeout_s` when the arm keeps up)."""

    joint: int
    silence_s: float
    timeout_s: float

    def describe(self) -> str:
        return (f"joint {self.joint + 1}: disabled by its own watchdog {self.silence_s * 1e3:.1f} ms after it last "
                f"heard the host (timeout {self.timeout_s * 1e3:.1f} ms)")


class EmulatedArm:
    """The simulated arm behind the emulated motors. It does not run by itself: `advance_to` integrates
    it up to a time of its clock (the wall clock when served on a bus, a stepped one in lockstep)."""

    def __init__(self, plant: SimPlant, watchdog_s: float | None = None, faults: InjectedFaults | None = None,
                 clock: Callable[[], float] = time.monotonic, max_catch_up_steps: int | None = MAX_CATCH_UP_STEPS):
        """watchdog_s: every motor's watchdog as it leaves the factory (None: none, as real motors ship);
        the device side changes it when the host sets the motor's own (set_watchdog).
        max_catch_up_steps: None on a stepped clock, which jumps on purpose (a lockstep host that skipped
        periods): the arm then integrates every step of a jump, as a real arm moves through the host's stall."""
        self.plant = plant
        self.max_catch_up_steps = max_catch_up_steps
        self.n = plant.q.shape[0]
        self.watchdog_s = np.full(self.n, np.inf if watchdog_s is None else float(watchdog_s))
        self.trips: list[WatchdogTrip] = []  # every watchdog expiry, in order
        self.listeners: list[Callable[[str], None]] = []  # told of watchdog changes, enables and trips
        self.trip_listeners: list[Callable[[int], None]] = []  # a device whose state must follow a trip
        self.faults = faults or InjectedFaults()
        self.clock = clock
        self._tau = np.zeros(self.n)
        self._enabled = np.zeros(self.n, bool)
        self._zero = np.zeros(self.n)
        self._last_command = np.full(self.n, -np.inf)
        self._cleared: set[int] = set()
        self._trips: set[int] = set()  # joints the CAN-timeout watchdog disabled
        self.watchdog_trips = 0
        self._lock = threading.RLock()  # an in-process host reads the truth from its own thread
        self._t0 = clock()
        self._steps = 0  # physics steps since start: the arm's own time is steps · dt

    # --- the EmulatedArm protocol of hilctl.driver ---

    def state(self, joint: int) -> tuple[float, float, float]:
        with self._lock:
            return (float(self.plant.q[joint] - self._zero[joint]), float(self.plant.v[joint]),
                    float(self._tau[joint]))

    def set_torque(self, joint: int, tau: float) -> None:
        with self._lock:
            if self._enabled[joint] and self.fault(joint) is None:
                self._tau[joint] = tau

    def set_enabled(self, joint: int, enabled: bool) -> None:
        with self._lock:
            if enabled and not self._enabled[joint]:
                self._last_command[joint] = self.clock()  # the watchdog counts from the enable
                self._say(f"joint {joint + 1}: enabled")
            self._enabled[joint] = enabled
            if enabled:
                self._trips.discard(joint)
            else:
                self._tau[joint] = 0.0

    def feed_watchdog(self, joint: int) -> None:
        """The motor heard the host (a command frame; a CiA 402 drive: the host's heartbeat)."""
        self._last_command[joint] = self.clock()

    def burst_view(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Every joint's (q, v, tau, enabled) now, q in the motors' zero: what a burst of commands is
        answered with at once (Device.handle_burst). None while a motor fault is injected or a watchdog has
        tripped: what fault() says of each joint then matters, frame by frame."""
        with self._lock:
            if self.faults.motor_fault or self._trips:
                return None
            return self.plant.q - self._zero, self.plant.v.copy(), self._tau.copy(), self._enabled.copy()

    def apply_burst(self, heard: np.ndarray, torques: np.ndarray) -> None:
        """A burst of commands applied: the motors of `heard` had their watchdog fed, and every joint's
        torque is now `torques` (set_torque's, for enabled joints: burst_view has it that none is faulted)."""
        with self._lock:
            self._last_command[heard] = self.clock()
            self._tau[:] = torques

    def set_watchdog(self, joint: int, seconds: float | None) -> None:
        """The motor's own watchdog as the host set it (None or 0: none)."""
        with self._lock:
            value = np.inf if not seconds else float(seconds)
            if value != self.watchdog_s[joint]:
                self.watchdog_s[joint] = value
                self._say(f"joint {joint + 1}: watchdog " + ("off" if value == np.inf else f"{value * 1e3:.1f} ms"))

    def _say(self, text: str) -> None:
        for listener in self.listeners:
            listener(text)

    def enabled(self, joint: int) -> bool:
        return bool(self._enabled[joint])

    def zero_position(self, joint: int) -> None:
        with self._lock:
            self._zero[joint] = self.plant.q[joint]

    def fault(self, joint: int) -> str | None:
        if joint in self._cleared:
            return None
        entry = self.faults.motor_fault.get(joint)
        if entry is not None and self.now() >= entry[0]:
            return entry[1]
        return "communication lost" if joint in self._trips else None

    def clear_fault(self, joint: int) -> None:
        self._cleared.add(joint)
        self._trips.discard(joint)

    # --- emulator side ---

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, d) of the simulated arm now, in the motors' zero (for the host's ground truth)."""
        with self._lock:
            q, v, d = self.plant.truth()
            return q - self._zero, v.copy(), d.copy()

    def start(self) -> None:
        """Time zero of the injected faults and of the physics."""
        self._t0, self._steps = self.clock(), 0

    def now(self) -> float:
        return self.clock() - self._t0

    def next_step_at(self) -> float:
        """The clock time at which the physics is next due."""
        return self._t0 + (self._steps + 1) * self.plant.dt

    def joint_reply_faults(self) -> bool:
        """Whether any injected fault acts on the replies of particular joints."""
        f = self.faults
        return bool(f.silent or f.malformed or f.wrong_id)

    def silent(self, joint: int) -> bool:
        dead = self.faults.die_at_s is not None and self.now() >= self.faults.die_at_s
        return dead or self._from(self.faults.silent, joint)

    def _from(self, faults: dict[int, float], joint: int) -> bool:
        t = faults.get(joint)
        return t is not None and self.now() >= t

    def garbled(self, joint: int, msg: can.Message) -> can.Message:
        """A joint's reply as the injected faults deform it: one byte short (a wrong DLC), or on the next
        arbitration ID (a reply ID set one off: another joint's, or one the arm does not use)."""
        data, aid = bytes(msg.data), msg.arbitration_id
        if self._from(self.faults.malformed, joint):
            data = data[:-1]
        if self._from(self.faults.wrong_id, joint):
            aid = (aid + 1) & (0x1FFFFFFF if msg.is_extended_id else 0x7FF)
        if (data, aid) == (bytes(msg.data), msg.arbitration_id):
            return msg
        return can.Message(arbitration_id=aid, data=data, is_extended_id=msg.is_extended_id)

    def reply_delay(self) -> float:
        late = self.faults.late_from_s
        return self.faults.late_s if late is not None and self.now() >= late else 0.0

    def check_watchdog(self, at: float | None = None) -> None:
        """Disable every enabled motor that has not heard the host for longer than its own watchdog."""
        now = self.clock() if at is None else at
        with self._lock:
            expired = self._enabled & (now - self._last_command > self.watchdog_s)
            for j in np.flatnonzero(expired):
                j = int(j)
                self._enabled[j] = False
                self._tau[j] = 0.0
                self._trips.add(j)
                self.watchdog_trips += 1
                trip = WatchdogTrip(j, float(now - self._last_command[j]), float(self.watchdog_s[j]))
                self.trips.append(trip)
                self._say(trip.describe())
                for listener in self.trip_listeners:
                    listener(j)

    def advance_to(self, now: float, max_steps: int | None = None) -> None:
        """Integrate the physics steps due by clock time `now` (at most `max_steps` of them), the watchdog
        checked at each step's time. Far behind (a stalled machine), it skips the lost steps rather than
        bursting through them."""
        dt = self.plant.dt
        due = math.floor((now - self._t0) / dt + 1e-9)
        if self.max_catch_up_steps is not None and due - self._steps > self.max_catch_up_steps:
            self._steps = due - 1
        if max_steps is not None:
            due = min(due, self._steps + max_steps)
        while self._steps < due:
            self._steps += 1
            with self._lock:
                self.check_watchdog(self._t0 + self._steps * dt)
                held_q, held = self.plant.q.copy(), ~self._enabled
                self.plant.exchange(np.where(self._enabled, self._tau, 0.0))
                # Disabled joints are braked: they keep their position and do not move.
                self.plant.q[held] = held_q[held]
                self.plant.v[held] = 0.0


class _ServerBus:
    """The bus as the device's canopen network sees it: its frames go out through the server (faults)."""

    def __init__(self, server: EmulatorServer):
        self._server = server

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._server.send(msg)

    def send_periodic(self, *args, **kwargs):
        return self._server.bus.send_periodic(*args, **kwargs)


class EmulatorServer:
    """Answers the host as the device side of the driver would: frames in (`receive`), replies out
    through `transmit`, or held back (late replies) until `send_due` sends them. The host driver (same
    parameters) tells which joint a reply belongs to, for the injected faults. Not thread-safe: one
    thread (or the lockstep exchange) drives it."""

    def __init__(self, device: Device, arm: EmulatedArm, host: Driver,
                 transmit: Callable[[can.Message], None] | None, bus: can.BusABC | None = None,
                 fd: bool = False, brs: bool = False):
        self.device, self.arm, self.host, self.bus = device, arm, host, bus
        # The motors' configured frame format: a motor set up for CAN FD answers in FD frames, one set up
        # for classic CAN in classic frames, whatever the host sends (as the hardware does).
        self.fd, self.brs = fd, fd and brs
        self.transmit = transmit or (lambda msg: None)  # lockstep connects its own later
        self.errors = 0
        self.handled = 0
        self._held: list[tuple[float, int, can.Message]] = []  # (due, seq, frame): late replies
        self._seq = itertools.count()
        self.network = None
        attach = getattr(device, "attach", None)
        if attach is not None:  # protocols whose device side lives in a canopen network (CiA 402)
            import canopen

            network = canopen.Network(_ServerBus(self))
            attach(network, arm)
            self.network = network

    def _joint_of(self, msg: can.Message) -> int | None:
        return self.host.joint_of(msg)

    def receive(self, msg: can.Message) -> None:
        """One frame from the bus, answered. The watchdog is the physics' to check, at every step: the
        arm is advanced to the present before a frame is received, so a command after a long silence
        finds its motor already disabled."""
        try:
            for reply in self.device.handle(msg, self.arm):
                self.send(reply)
            if self.network is not None:
                for listener in self.network.listeners:
                    listener.on_message_received(msg)
            self.handled += 1
        except Exception:  # noqa: BLE001 - an emulator that dies on one frame is no emulator
            self.errors += 1

    def receive_burst(self, msgs: list[can.Message]) -> None:
        """Frames that arrived together (a cycle's commands), answered at once where the device has a
        fast form for them (Device.handle_burst), else one by one, as `receive`."""
        replies = None
        if len(msgs) > 1 and self.network is None:
            try:
                replies = self.device.handle_burst(msgs, self.arm)
            except Exception:  # noqa: BLE001 - as in receive: the frames are then handled one by one
                replies = None
        if replies is None:
            for msg in msgs:
                self.receive(msg)
            return
        for reply in replies:
            self.send(reply)
        self.handled += len(msgs)

    def send(self, msg: can.Message) -> None:
        if self.arm.joint_reply_faults():  # which joint a reply is of matters only to these
            joint = self._joint_of(msg)
            if self.arm.silent(-1 if joint is None else joint):
                return
            if joint is not None:
                msg = self.arm.garbled(joint, msg)
        elif self.arm.silent(-1):
            return
        delay = self.arm.reply_delay()
        if delay:
            heapq.heappush(self._held, (self.arm.clock() + delay, next(self._seq), msg))
        else:
            self._transmit(msg)

    def next_due(self) -> float:
        """Clock time of the next held-back reply (inf: none)."""
        return self._held[0][0] if self._held else math.inf

    def send_due(self, now: float) -> None:
        while self._held and self._held[0][0] <= now:
            self._transmit(heapq.heappop(self._held)[2])

    def _transmit(self, msg: can.Message) -> None:
        msg.is_fd, msg.bitrate_switch = self.fd, self.brs
        try:
            self.transmit(msg)
        except can.CanError:
            self.errors += 1

    def close(self) -> None:
        detach = getattr(self.device, "detach", None)
        if detach is not None:
            detach()


def settle_heap() -> None:
    """A full collection, and what is allocated by now (NumPy, Pinocchio, the compiled kernels: most of the
    heap) never scanned again: a collection over it held replies back by ~10 ms, three cycles of silence
    at 400 Hz. Called before the arm says it is ready, not as it starts serving: the collection takes
    ≈ 0.15 s, and on a slow machine several times that, longer than a host waits for a register reply."""
    gc.collect()
    gc.freeze()


def serve(server: EmulatorServer, bus: can.BusABC, stop: threading.Event, idle_s: float = 0.05,
          answered: Callable[[], None] | None = None) -> None:
    """Serve on a bus in real time until `stop`: one thread answers each frame as it arrives, sends held
    replies when due, and integrates the physics between frames (the arm's clock is the wall clock). The
    heap is the caller's to settle first (settle_heap).
    answered: called after each batch of frames is answered, before the replies leave (e.g. to publish
    the ground truth of the state the replies carry, once a cycle)."""
    arm = server.arm
    flush = getattr(bus, "flush_tx", lambda: None)  # a bus that queues what is sent (socketcand's server)
    while not stop.is_set():
        wake = min(arm.next_step_at(), server.next_due())
        msg = bus.recv(timeout=min(max(0.0, wake - arm.clock()), idle_s))
        if msg is not None:
            burst = []
            while msg is not None:  # a cycle's commands are answered together, the physics after them
                burst.append(msg)
                msg = bus.recv(timeout=0.0)
            server.receive_burst(burst)
            if answered is not None:
                answered()
        now = arm.clock()
        server.send_due(now)
        flush()
        arm.advance_to(now, max_steps=1)  # behind, the next step comes after another look at the bus


class ServedThread:
    """`serve` on its own thread of this process: the in-process form of the emulated arm (tests)."""

    def __init__(self, server: EmulatorServer, bus: can.BusABC):
        self.server, self.bus = server, bus
        self._stop = threading.Event()
        self._thread = threading.Thread(target=serve, args=(server, bus, self._stop), name="emulated-arm",
                                        daemon=True)
        settle_heap()
        server.arm.start()
        self._thread.start()

    def threads(self) -> tuple[int, ...]:
        return (self._thread.native_id,) if self._thread.native_id else ()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.close()
