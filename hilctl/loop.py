"""The one place that runs a control cycle, for every plant and clock.

    y     = plant.exchange(τ_{k-1})       one I/O call per cycle (the initial read at k = 0)
    est   = observer.update(y, τ_{k-1})   q̂, q̂̇, â of step k
    ref   = trajectory.sample(t_k)
    τ_c   = controller.compute(ref, est)
    τ_k   = shaper.shape(τ_c, …)          after supervision
    log.write_cycle(…)                    a copy and a queue put; never blocks
    clock.wait_next()
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from hilctl import seams
from hilctl.errors import HilctlError, LogError, SafetyFault
from hilctl.log_format import TIMING_TOPIC
from hilctl.stats import RunStats


@dataclass
class LoopParts:
    """What each part must offer: hilctl.seams."""

    plant: seams.Plant
    observer: seams.Observer
    controller: seams.Controller
    shaper: seams.Shaper
    supervisor: seams.Supervisor
    trajectory: seams.Trajectory
    clock: seams.Clock
    log: seams.CycleLog
    stats: seams.Stats
    inertia_times: Callable[[np.ndarray, np.ndarray], np.ndarray]
    n_cycles: int
    # A simulated run's compiled stretches of cycles (hilctl.sim_cycles.CompiledCycles), or None.
    stretches: seams.Stretches | None = None


@dataclass
class LoopOutcome:
    cycles: int
    reason: str
    fault: bool
    interrupted: bool = False
    timing: dict[str, float] | None = None  # real-time runs: lateness statistics (s), missed periods


def run_loop(parts: LoopParts, progress: Callable[[int], None] | None = None,
             progress_every: int = 100, prepare: Callable[[], None] | None = None) -> LoopOutcome:
    """prepare: set-up just before the bring-up (real-time tuning), inside the loop's guard, so that a
    Ctrl-C during it ends the run like one at any later moment."""
    plant, obs, ctrl, shaper, sup = parts.plant, parts.observer, parts.controller, parts.shaper, parts.supervisor
    traj, clock, log, stats = parts.trajectory, parts.clock, parts.log, parts.stats
    truth = plant.has_truth
    n = obs.q.shape[0]
    row = np.zeros((len(log.fields), n))
    REF, Y, EST, D, E, S, TAU_C, TAU = (_block(log.fields, *names) for names in ROW_BLOCKS)
    TRUTH = _block(log.fields, *TRUTH_BLOCK) if truth else None
    tau = np.zeros(n)
    k, t, done = 0, 0.0, 0
    cycle, written = -1, -1  # the cycle under way, and the last one logged

    def fill_row(ref, y, e, s, tau_c, tau) -> None:
        row[REF], row[Y], row[EST], row[D] = ref, y, obs.state, parts.inertia_times(obs.q, obs.a)
        row[E], row[S], row[TAU_C], row[TAU] = e, s, tau_c, tau
        if truth:
            row[TRUTH] = plant.truth()

    # Stays so only if something unexpected (a bug) escapes the loop; the log still says so.
    reason, fault, interrupted = "aborted by an internal error", True, False
    realtime = clock.realtime
    perf = time.perf_counter
    # Timed: a real-time loop, or a simulation paced to the wall clock (its lateness is shown, not enforced).
    timing = Timing(parts.n_cycles) if realtime or clock.paced else None
    overruns = 0
    try:  # from here on torque may be enabled: every way out goes through plant.stop()
        if prepare is not None:
            prepare()
        y = plant.start()
        obs.reset(y)
        shaper.reset()
        traj.start_from(y)
        log.event(0.0, "start", "run started", f"{parts.n_cycles} cycles")
        clock.start()
        in_python = -1  # the cycle a compiled stretch stopped before, since it faults: told and logged here
        while (k := clock.k) < parts.n_cycles:
            if parts.stretches is not None and k != in_python:
                # Held: a Ctrl-C landing in the compiled call must not leave its cycles counted (the
                # statistics, the clock) but unlogged. A stretch is a few milliseconds.
                with signals_held():
                    ran, rows, faults_next = parts.stretches.run(k, parts.n_cycles)
                    if ran:
                        cycle = written = k + ran - 1
                        t = cycle * clock.dt
                        tau = parts.stretches.tau.copy()
                        ks = np.arange(k, k + ran)
                        log.write_cycles(ks, ks * clock.dt, rows)
                        done += ran
                if log.failed is not None:
                    raise LogError(f"log writer failed: {log.failed}")
                if ran and progress is not None and (last := cycle // progress_every * progress_every) >= k:
                    progress(last)
                if faults_next:
                    in_python = k + ran
                continue
            periods, cycle = k - cycle, k  # more than one where a real-time clock skipped periods
            t = clock.now()
            t_read = perf()
            if realtime:
                sup.check_gap(clock.missed_now, clock.lateness, clock.dt)
            if k:
                y = plant.exchange(tau)
                sup.check_plant(plant)  # before the observer takes a stale or faulted reading
            t_obs = perf()
            if k:
                # The torque the measured state evolved under: the one just sent in simulation, the
                # one before on a bus, whose replies carry the state from before the command they answer.
                obs.update(y, plant.measured_under, periods)
            t_ctrl = perf()
            ref = traj.sample(t)
            q_d, qd_d, qdd_d = ref
            tau_c, e, s = ctrl.compute(q_d, qd_d, qdd_d, obs.q, obs.qd, obs.a)
            t_shape = perf()
            sup.check(y, obs.qd, e)
            tau = shaper.shape(tau_c, y, obs.qd)
            t_write = perf()
            fill_row(ref, y, e, s, tau_c, tau)
            if truth:
                stats.add(t, q_d - row[TRUTH.start], tau)
            else:
                stats.add(t, e, tau)
            log.write_cycle(k, t, row)
            written = k
            done += 1
            if log.failed is not None:
                raise LogError(f"log writer failed: {log.failed}")
            if timing is not None:
                missed = clock.missed_now
                phases = (t_obs - t_read, t_ctrl - t_obs, t_shape - t_ctrl, t_write - t_shape, perf() - t_write)
                timing.add(clock.lateness)
                log.record(TIMING_TOPIC, t, {"k": k, "t": t, "lateness": clock.lateness, "read": phases[0],
                                             "observe": phases[1], "control": phases[2], "shape": phases[3],
                                             "write": phases[4], "missed": missed})
                if realtime:
                    overruns = overruns + 1 if clock.overran else 0
                    if overruns >= sup.max_consecutive_overruns:
                        raise SafetyFault(f"{overruns} consecutive cycles missed their deadline")
            if progress is not None and k % progress_every == 0:
                progress(k)
            clock.wait_next()
        reason, fault = "completed", False
    except KeyboardInterrupt as exc:
        reason, fault, interrupted = f"interrupted ({exc or 'Ctrl-C'})", True, True
    except HilctlError as exc:  # a safety fault, a dead log writer, a bus or an arm that refused
        reason, fault = str(exc), True
        if cycle > written and log.failed is None:
            # The cycle that tripped the fault is logged too, with the values that tripped it: its
            # reference, the measurement and estimates as the loop held them, what the controller asked
            # for on them, and no torque applied (none was sent: the stop sequence follows).
            ref = traj.sample(t)
            tau_c, e, s = ctrl.compute(*ref, obs.q, obs.qd, obs.a)
            fill_row(ref, y, e, s, tau_c, 0.0)
            log.write_cycle(cycle, t, row)
            done += 1
        log.event(t, "fault", reason, f"cycle {max(cycle, 0)}")  # the cycle under way (the last of a stretch)
    finally:
        with signals_held():  # a second Ctrl-C must not cut the stop sequence short
            plant.stop()
            log.event(t, "stop", reason, f"{done} cycles")
    if progress is not None:
        progress(done)
    return LoopOutcome(cycles=done, reason=reason, fault=fault, interrupted=interrupted,
                       timing=None if timing is None else timing.summary(clock.missed))


# The row's blocks, each a run of consecutive fields of the log's layout filled by one assignment.
ROW_BLOCKS = (("q_des", "qd_des", "qdd_des"), ("q_meas",), ("q_hat", "qd_hat", "a_hat"), ("d_hat",), ("e",), ("s",),
              ("tau_ctrl",), ("tau_applied",))
TRUTH_BLOCK = ("q_true", "qd_true", "d_true")


def _block(fields: tuple[str, ...], *names: str) -> slice | int:
    """Where the named fields sit in a row of the log's layout: an index for one, a slice for a run."""
    start = fields.index(names[0])
    if fields[start:start + len(names)] != names:
        raise ValueError(f"the log's layout does not hold {', '.join(names)} in this order, one after another")
    return start if len(names) == 1 else slice(start, start + len(names))


def compile_kernels(observer: seams.Observer, trajectory: seams.Trajectory, controller: seams.Controller,
                    supervisor: seams.Supervisor, shaper: seams.Shaper,
                    inertia_times: Callable[[np.ndarray, np.ndarray], np.ndarray], n: int) -> None:
    """One dry pass through a cycle's compute on a zero state. The first call of a compiled kernel
    compiles it (seconds, after an install) or loads it from the cache (≈ 0.3 s in all), which must
    happen before the bus is even opened, never in the first cycle of an arm holding itself up. The loop
    resets what this touches (the observer's estimate and covariance, the shaper's last torque)."""
    zero = np.zeros(n)
    observer.update(zero, zero, 2)  # two periods: the path after skipped periods is loaded too
    q_d, qd_d, qdd_d = trajectory.sample(0.0)
    _, e, _ = controller.compute(q_d, qd_d, qdd_d, zero, zero, zero)
    try:
        supervisor.check(zero, zero, e)
    except SafetyFault:
        pass  # a zero pose may well be outside the limits; only the compilation matters here
    shaper.shape(zero, zero, zero)
    inertia_times(zero, zero)
    RunStats(n, 0.0).add(0.0, zero, zero)


HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextmanager
def signals_held():
    """SIGINT, SIGTERM and SIGHUP that arrive while the block runs take effect after it (main thread only).

    Not by blocking them: the kernel hands a process-directed signal (Ctrl-C, kill) to any thread that does
    not block it (the log writer, the bus reader), and Python then runs the handler on the main thread all
    the same. So the handlers only note the signal during the block; it is raised again after it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted: list[int] = []
    previous = {}
    for signum in HELD_SIGNALS:
        handler = signal.getsignal(signum)
        if handler is not None:  # None: installed outside Python, cannot be put back
            previous[signum] = signal.signal(signum, lambda n, frame: noted.append(n))
    try:
        yield
    finally:
        _put_back(list(previous.items()))
        for signum in dict.fromkeys(noted):
            signal.raise_signal(signum)  # the handler of before runs now (e.g. KeyboardInterrupt)


def _put_back(handlers: list) -> None:
    """Every handler back, even where one already back runs meanwhile and raises (a Ctrl-C landing between
    two of them): a handler left noting would swallow that signal from then on."""
    if handlers:
        try:
            signal.signal(*handlers[0])
        finally:
            _put_back(handlers[1:])


class Timing:
    """Per-cycle lateness, preallocated (no allocation on the control thread), summarised at the end."""

    def __init__(self, n: int):
        self.lateness = np.zeros(n)
        self.count = 0

    def add(self, lateness: float) -> None:
        if self.count < self.lateness.size:
            self.lateness[self.count] = lateness
            self.count += 1

    def summary(self, missed: int) -> dict[str, float]:
        x = self.lateness[: self.count]
        if not x.size:
            return {"cycles": 0, "missed": missed}
        return {"cycles": int(x.size), "mean": float(x.mean()), "std": float(x.std()),
                "p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
                "max": float(x.max()), "missed": int(missed)}
