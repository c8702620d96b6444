"""The seams between the loop (hilctl.loop) and its parts: what each part must offer, as Protocols.

For readers and type checkers only, never checked at run time: an isinstance a cycle would cost the loop,
and every implementation states each member itself (a neutral value where it has nothing to say, such as
a plant without motors that has no faults), so that the loop reads them without a getattr default.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from pathlib import Path

# Three n-vectors (q, q̇, q̈ of a reference; q, q̇, d of the truth): rows of a (3, n) array, or a tuple.
Rows = np.ndarray | tuple[np.ndarray, np.ndarray, np.ndarray]


class PlantHealth(Protocol):
    """What supervision reads of a plant's feedback after each exchange (hilctl.safety.Supervisor)."""

    faults: dict[int, str]  # joint → the fault its motor reports this cycle
    stale_cycles: np.ndarray  # per joint, cycles since its last fresh reading; empty where none can go stale


class Plant(PlantHealth, Protocol):
    has_truth: bool  # truth() gives the true state (a simulation, an emulated arm), to log beside the estimates
    torque_lag: int  # measured_under is the command this many logged cycles before (the log's metadata, replay)

    @property
    def measured_under(self) -> np.ndarray:
        """The torque the latest measurement's state evolved under: what the observer predicts with."""

    def start(self) -> np.ndarray:
        """The first measurement; on a bus, torque is enabled (a zero command) from here on."""

    def exchange(self, tau: np.ndarray) -> np.ndarray:
        """Send τ, return the next measurement: the one I/O call of a cycle."""

    def truth(self) -> Rows:
        """Rows q, q̇, d of the true state; asked only where has_truth."""

    def stop(self) -> None:
        """Zero torque and disable; idempotent, and it must not raise."""


class Observer(Protocol):
    state: np.ndarray  # rows q̂, q̂̇, â (logged as one block)
    q: np.ndarray  # views of state's rows
    qd: np.ndarray
    a: np.ndarray

    def reset(self, y0: np.ndarray) -> None: ...

    def update(self, y: np.ndarray, tau_prev: np.ndarray, periods: int = 1) -> None:
        """y measured `periods` periods after the last update (a real-time loop's skips), under tau_prev."""


class Controller(Protocol):
    def compute(self, q_d: np.ndarray, qd_d: np.ndarray, qdd_d: np.ndarray, q_hat: np.ndarray,
                qd_hat: np.ndarray, a_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(τ_c, e, s); pure: the loop computes a faulted cycle's again to log it."""


class Shaper(Protocol):
    def reset(self) -> None: ...

    def shape(self, tau_raw: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray: ...


class Supervisor(Protocol):
    max_consecutive_overruns: int

    def check_gap(self, missed: int, lateness: float, dt: float) -> None: ...

    def check_plant(self, plant: PlantHealth) -> None: ...

    def check(self, q: np.ndarray, qd: np.ndarray, e: np.ndarray) -> None: ...


class Trajectory(Protocol):
    """The reference. The loop calls start_from(q0) with the measured pose once, before the first cycle
    (a reference that does not start from it, hilctl.trajectory.Sine, ignores it)."""

    def start_from(self, q0: np.ndarray) -> None: ...

    def sample(self, t: float) -> Rows: ...


class Clock(Protocol):
    """Every clock has every member: a stepped one says it is neither real-time nor paced, and that it is
    never late."""

    realtime: bool  # deadlines are enforced: lateness is supervised, the process tuned for real time
    paced: bool  # stepped, at the wall clock's pace: lateness is logged, not enforced
    dt: float
    k: int  # the cycle under way
    missed: int  # periods skipped over the run
    missed_now: int  # periods skipped just before the cycle under way
    lateness: float  # s, how late the cycle under way started
    overran: bool  # the last cycle ran past the next deadline

    def start(self) -> None: ...

    def now(self) -> float:
        """The cycle's scheduled time."""

    def wait_next(self) -> None: ...


class CycleLog(Protocol):
    """What the loop writes to: the run's log, or the live view's tee of it. No call may block."""

    fields: tuple[str, ...]  # the layout of a row

    @property
    def failed(self) -> BaseException | None:
        """The writer's error, once it has died: the loop stops on it."""

    def write_cycle(self, k: int, t: float, values: np.ndarray) -> None: ...

    def write_cycles(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        """Many cycles at once, (N,), (N,), (N, fields, joints): a simulation's compiled stretches (a log
        without it, such as the live view's tee, runs with none)."""

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None: ...

    def record(self, topic: str, t: float, payload: dict) -> None: ...

    def frame(self, t: float, direction: str, msg) -> None:
        """A python-can Message sent ("tx") or received ("rx") at t, for /can/frames."""


class Log(CycleLog, Protocol):
    """A run's whole log (hilctl.log.RunLog, a sweep's MemoryLog), as the experiment sees it."""

    start_ns: int  # log_time of t = 0
    dropped: int  # cycles and events not logged

    @property
    def cycles_written(self) -> int: ...

    def writer_thread(self) -> int | None:
        """Native id of a thread that writes it (given real-time priority), None without one."""

    def close(self) -> None: ...


class LogFactory(Protocol):
    """What makes a run's log (Experiment.run's log_type): RunLog's constructor, or one like it."""

    def __call__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str], *,
                 lossless: bool, extra_topics: tuple[str, ...], records: dict[str, dict[str, str]],
                 own_process: bool) -> Log: ...


class Stretches(Protocol):
    """Cycles run many at a time in compiled code, with the parts' own kernels (hilctl.sim_cycles)."""

    tau: np.ndarray  # the torque the last cycle applied

    def run(self, k: int, stop: int) -> tuple[int, np.ndarray, bool]:
        """Cycles from k, fewer than stop − k where it chooses: (how many ran, their rows, whether the next
        one faults and must run in the loop's Python); every part's state and the clock brought up to date."""


class Stats(Protocol):
    def add(self, t: float, e: np.ndarray, tau: np.ndarray) -> None: ...
