"""An emulated arm on a CAN bus: the device side of a driver, backed by the simulated arm.

It behaves like the hardware: the physics runs on its own clock, a reply carries the state from
before the command it answers, a motor that stops hearing commands disables itself (CAN-timeout
watchdog), disabled joints hold still (brakes), and faults can be injected: a joint stops replying,
replies with the wrong length or on the wrong ID, a motor raises a fault flag, replies come late, the
whole arm dies.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from hilctl.driver import Device, Driver
from hilctl.plants.sim import SimPlant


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


class EmulatedArm:
    """The simulated arm behind the emulated motors, integrated in real time on its own thread."""

    def __init__(self, plant: SimPlant, watchdog_s: float, faults: InjectedFaults | None = None):
        self.plant = plant
        self.n = plant.q.shape[0]
        self.watchdog_s = watchdog_s
        self.faults = faults or InjectedFaults()
        self._tau = np.zeros(self.n)
        self._enabled = np.zeros(self.n, bool)
        self._zero = np.zeros(self.n)
        self._last_command = np.full(self.n, -np.inf)
        self._cleared: set[int] = set()
        self._trips: set[int] = set()  # joints the CAN-timeout watchdog disabled
        self.watchdog_trips = 0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._physics, name="emulated-arm", daemon=True)

    # --- the EmulatedArm protocol of hilctl.driver ---

    def state(self, joint: int) -> tuple[float, float, float]:
        with self._lock:
            return (float(self.plant.q[joint] - self._zero[joint]), float(self.plant.v[joint]),
                    float(self._tau[joint]))

    def set_torque(self, joint: int, tau: float) -> None:
        with self._lock:
            self._last_command[joint] = time.monotonic()
            if self._enabled[joint] and self.fault(joint) is None:
                self._tau[joint] = tau

    def set_enabled(self, joint: int, enabled: bool) -> None:
        with self._lock:
            self._enabled[joint] = enabled
            self._last_command[joint] = time.monotonic()
            if enabled:
                self._trips.discard(joint)
            else:
                self._tau[joint] = 0.0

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

    def now(self) -> float:
        return time.monotonic() - self._t0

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

    def _physics(self) -> None:
        dt = self.plant.dt
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                now = time.monotonic()
                expired = self._enabled & (now - self._last_command > self.watchdog_s)
                for j in np.flatnonzero(expired):
                    self._enabled[j] = False
                    self._tau[j] = 0.0
                    self._trips.add(int(j))
                    self.watchdog_trips += 1
                held_q, held = self.plant.q.copy(), ~self._enabled
                self.plant.exchange(np.where(self._enabled, self._tau, 0.0))
                # Disabled joints are braked: they keep their position and do not move.
                self.plant.q[held] = held_q[held]
                self.plant.v[held] = 0.0
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()  # fell behind: skip, as a real clock would not burst

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)


class _SilencingBus:
    """The bus as the device side sees it: frames of joints told to be silent never leave."""

    def __init__(self, bus: can.BusABC, server: EmulatorServer):
        self._bus, self._server = bus, server

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._server.send(msg)

    def __getattr__(self, name):
        return getattr(self._bus, name)


class EmulatorServer(can.Listener):
    """Answers the host on a bus as the device side of the driver would. The host driver (same
    parameters) tells which joint a reply belongs to, for the injected faults."""

    def __init__(self, bus: can.BusABC, device: Device, arm: EmulatedArm, host: Driver):
        self.bus, self.device, self.arm, self.host = bus, device, arm, host
        self.errors = 0
        self.handled = 0
        self.notifier = can.Notifier(bus, [self], timeout=0.05)
        attach = getattr(device, "attach", None)
        if attach is not None:  # protocols whose device side lives in a canopen network (CiA 402)
            import canopen

            network = canopen.Network(_SilencingBus(bus, self))
            network.notifier = self.notifier
            for listener in network.listeners:
                self.notifier.add_listener(listener)
            attach(network, arm)
            self.network = network

    def _joint_of(self, msg: can.Message) -> int | None:
        try:
            decoded = self.host.decode(msg)
        except Exception:  # noqa: BLE001 - not a reply the host understands: not a joint's
            return None
        return None if decoded is None else decoded[0]

    def on_message_received(self, msg: can.Message) -> None:
        try:
            for reply in self.device.handle(msg, self.arm):
                self.send(reply)
            self.handled += 1
        except Exception:  # noqa: BLE001 - an emulator that dies on one frame is no emulator
            self.errors += 1

    def send(self, msg: can.Message) -> None:
        joint = self._joint_of(msg)
        if self.arm.silent(-1 if joint is None else joint):
            return
        if joint is not None:
            msg = self.arm.garbled(joint, msg)
        delay = self.arm.reply_delay()
        if delay:
            threading.Timer(delay, self._send_now, (msg,)).start()
        else:
            self._send_now(msg)

    def _send_now(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.01)
        except can.CanError:
            self.errors += 1

    def on_error(self, exc: Exception) -> None:
        self.errors += 1

    def threads(self) -> tuple[int, ...]:
        """Native ids of the threads that read the bus and answer (python-can's Notifier readers)."""
        return tuple(t.native_id for t in getattr(self.notifier, "_readers", []) if getattr(t, "native_id", None))

    def stop(self) -> None:
        """Notifier calls this on stop; nothing to release here."""

    def close(self) -> None:
        self.notifier.stop(timeout=1.0)
