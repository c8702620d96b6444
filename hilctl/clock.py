"""Clocks injected into the loop. The loop asks `now()` for the cycle's time and calls `wait_next()`
at the end of each cycle; a stepped clock returns at once, a real-time one sleeps to a deadline."""

from __future__ import annotations


class SimClock:
    """Stepped simulation time: cycle k is at k·dt, and the next cycle starts as soon as the machine can."""

    # No wall clock to keep up with: never late, nothing skipped (hilctl.seams.Clock).
    realtime = paced = overran = False
    missed = missed_now = 0
    lateness = 0.0

    def __init__(self, dt: float):
        self.dt = dt
        self.k = 0

    def start(self) -> None:
        self.k = 0

    def now(self) -> float:
        return self.k * self.dt

    def wait_next(self) -> None:
        self.k += 1


class _WallClock:
    """Cycles against the wall clock from start(): k, the counts of missed periods and the lateness, the
    scheduled time k·dt. Subclasses say how a cycle waits for its deadline (wait_next)."""

    realtime = paced = overran = False  # each subclass sets what it keeps to (RealTimeClock: its overruns too)

    def __init__(self, dt: float, time_source=None):
        """time_source: what has perf_counter() and sleep() (the time module; a fake one in tests)."""
        import time

        self._time = time if time_source is None else time_source
        self.dt = dt
        self.k = 0
        self.missed = 0  # periods skipped over the run
        self.missed_now = 0  # periods skipped just before the current cycle
        self.lateness = 0.0  # how late the current cycle started, s
        self.t0 = 0.0

    def start(self) -> None:
        self.k, self.missed, self.missed_now, self.lateness = 0, 0, 0, 0.0
        self.t0 = self._time.perf_counter()

    def now(self) -> float:
        """The cycle's scheduled time (the reference is sampled on the grid, not at the jittery wake-up)."""
        return self.k * self.dt


class PacedClock(_WallClock):
    """Stepped simulation time at the wall clock's pace (a live view shows the arm as it would move): cycle k
    starts no earlier than k·dt − lead_s after the start. A simulation never skips a cycle, so when the
    machine falls a whole period behind the pace slips (later deadlines move by the periods lost, counted in
    `missed`) instead of running cycles back to back to catch up. It sleeps only once the loop is more than
    lead_s ahead, and then to the deadline: on a busy machine each sleep costs a wait for a core, so a
    few ms ahead (invisible to a viewer) keeps the pace where a sleep every cycle lost it (measured on a
    machine with five other users: 0.68× against 0.47× real time, medians of four 2 s runs). No spin."""

    paced = True

    def __init__(self, dt: float, lead_s: float = 0.005, time_source=None):
        super().__init__(dt, time_source)
        self.lead_s = lead_s

    def wait_next(self) -> None:
        perf, dt = self._time.perf_counter, self.dt
        self.k += 1
        target = self.t0 + (self.k + self.missed) * dt
        behind = perf() - target
        self.missed_now = int(behind / dt) if behind > dt else 0
        self.missed += self.missed_now
        target += self.missed_now * dt
        remaining = target - perf()
        if remaining > self.lead_s:
            self._time.sleep(remaining)
        self.lateness = max(0.0, perf() - target)


class RealTimeClock(_WallClock):
    """Absolute deadlines at a fixed period: next = start + k·dt, never now + dt. A missed deadline
    skips the lost periods and counts them instead of bursting to catch up. It sleeps until shortly
    before a deadline, then spins the rest (never a busy loop for a whole period)."""

    realtime = True

    def __init__(self, dt: float, spin_s: float = 200e-6, time_source=None):
        super().__init__(dt, time_source)
        self.spin_s = spin_s
        self.overran = False  # the last cycle ran past the next deadline

    def wait_next(self) -> None:
        perf, dt = self._time.perf_counter, self.dt
        self.k += 1
        target = self.t0 + self.k * dt
        now = perf()
        self.missed_now = 0
        self.overran = now > target  # the cycle did not finish before the next deadline
        if now > target + dt:  # a whole period or more lost: skip to the next deadline still ahead
            skip = int((now - self.t0) / dt) + 1 - self.k
            self.k += skip
            self.missed += skip
            self.missed_now = skip
            target = self.t0 + self.k * dt
        remaining = target - perf() - self.spin_s
        if remaining > 0:
            self._time.sleep(remaining)
        while perf() < target:
            pass
        self.lateness = perf() - target


def tune_for_realtime(priority: int, cpu: int | None, helper_threads: tuple[int, ...] = (),
                      background_threads: tuple[int, ...] = ()) -> list[str]:
    """SCHED_FIFO at a modest priority and CPU affinity where permitted; what could not be done, in
    words (an unprivileged user gets a working loop with more jitter, not an error). helper_threads
    (native ids, e.g. the bus reader) get the same priority, else the loop would wait on a thread the
    scheduler ranks below it. background_threads (the log writer) get one less: ordinary processes
    cannot deschedule them while they hold the interpreter's lock the loop needs, and they never keep a
    core from the loop or from an emulated arm."""
    import os

    _lower_timer_slack()
    notes = []
    for threads, prio in ((helper_threads, priority), (background_threads, max(1, priority - 1))):
        for tid in threads if priority > 0 else ():
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
            except (AttributeError, OSError):
                pass  # reported below for the loop itself, which fails the same way
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (AttributeError, OSError) as exc:
            notes.append(f"CPU affinity to core {cpu} not set ({exc.strerror if hasattr(exc, 'strerror') else exc})")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (AttributeError, OSError) as exc:
            notes.append(f"SCHED_FIFO not set ({getattr(exc, 'strerror', None) or exc}); running with normal priority")
    return notes


def _lower_timer_slack() -> None:
    """Linux lets a thread's sleep overrun by its timer slack (50 µs by default) to batch wake-ups; at
    1 µs the loop's sleep ends where the clock asked, inside its spin window before the deadline."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1000)  # PR_SET_TIMERSLACK, in ns
    except (OSError, AttributeError):
        pass


def untune() -> None:
    import os

    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
