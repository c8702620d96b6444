"""Lockstep: the emulated arm answering inside the host's exchange, on a stepped clock.

Nothing here waits on the wall clock. A frame the host sends is handled by the emulated device at once
and its replies are handed to the host's transport before `send` returns; a reply held back (an
injected late reply) is handed over when the stepped time reaches it; a reply that never comes makes
the host's collect advance the time to its deadline. The loop's clock steps the same time by one period
a cycle, and the arm's physics follows it. So a run against a lockstep arm gives the same frames, the
same faults and the same counts on any machine, however slow or busy — the form for tests of behaviour.
Real-time behaviour is measured against the arm in its own process (hilctl.emulator_process, bench/).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import can

from hilctl.clock import SimClock

if TYPE_CHECKING:
    from hilctl.emulator import EmulatorServer


class SteppedTime:
    """The one time of a lockstep run, in seconds; it only moves forward, when told to."""

    def __init__(self) -> None:
        self.t = 0.0
        self.listeners: list = []  # called with the new time after each advance

    def __call__(self) -> float:
        return self.t

    def advance_to(self, t: float) -> None:
        if t > self.t:
            self.t = t
            for listener in self.listeners:
                listener(t)


class LockstepClock(SimClock):
    """The loop's stepped clock on a lockstep run's time: cycle k starts at start + k·dt."""

    def __init__(self, dt: float, time: SteppedTime):
        super().__init__(dt)
        self.time = time
        self.t0 = 0.0

    def start(self) -> None:
        super().start()
        self.t0 = self.time()

    def wait_next(self) -> None:
        super().wait_next()
        self.time.advance_to(self.t0 + self.k * self.dt)


class _SteppedTask:
    def __init__(self, msg: can.Message, period: float, start: float):
        self.msg, self.period, self.next_at, self.stopped = msg, period, start, False

    def stop(self) -> None:
        self.stopped = True


class LockstepBus(can.BusABC):
    """The host's bus to a lockstep emulated arm. `can_filters` are the host's, applied as a controller's
    acceptance filter would; the device sees every frame the host sends."""

    def __init__(self, time: SteppedTime, channel: str = "lockstep", can_filters=None, **kwargs):
        self.time = time
        self.channel_info = channel
        self.server: EmulatorServer | None = None
        self.listener = None  # the host transport's frame callback
        self._periodic: list[_SteppedTask] = []
        time.listeners.append(self._advanced)
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def connect(self, server: EmulatorServer) -> None:
        self.server = server
        server.transmit = self._to_host

    def _to_host(self, msg: can.Message) -> None:
        if self.listener is not None and self._matches_filters(msg):
            self.listener.on_message_received(msg)

    def _advanced(self, t: float) -> None:
        for task in list(self._periodic):  # what the host sends by itself (a heartbeat), due by now
            while not task.stopped and task.next_at <= t:
                self.send(task.msg)
                task.next_at += task.period
        if self.server is not None:
            self.server.arm.advance_to(t)
            self.server.send_due(t)

    def _send_periodic_internal(self, msgs, period: float, duration=None, autostart: bool = True,
                                modifier_callback=None) -> _SteppedTask:
        """A periodic frame on the stepped time (python-can's own would send it from a thread, on the wall
        clock), the first at once."""
        msg = msgs[0] if isinstance(msgs, (list, tuple)) else msgs
        task = _SteppedTask(msg, period, self.time())
        self._periodic.append(task)
        self.send(msg)
        task.next_at += period
        return task

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.server is not None:
            self.server.receive(msg)

    def wait(self, deadline: float) -> None:
        """The host waits for a frame until `deadline`: time moves to the next held reply if it is due
        by then (handing it over), else to the deadline."""
        due = self.server.next_due() if self.server is not None else deadline
        self.time.advance_to(min(due, deadline))

    def _recv_internal(self, timeout: float | None):
        return None, False  # frames reach the host through `listener`, inside send() and wait()
