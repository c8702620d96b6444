"""Clocks injected into the loop. The loop asks `now()` for the cycle's time and calls `wait_next()`
at the end of each cycle; a stepped clock returns at once, a real-time one sleeps to a deadline."""

from __future__ import annotations


class SimClock:
    """Stepped simulation time: cycle k is at k·dt, and the next cycle starts as soon as the machine can."""

    def __init__(self, dt: float):
        self.dt = dt
        self.k = 0

    def start(self) -> None:
        self.k = 0

    def now(self) -> float:
        return self.k * self.dt

    def wait_next(self) -> None:
        self.k += 1
