"""Sweeps: one profile run over a grid and random samples of its keys, each strategy, many seeds.

A point is (strategy, parameter values, seed): an ordinary simulated run. Its identity is a hash of
its resolved profile (seed and strategy included), so running the same sweep again finds the points
already finished in the sweep's folder and skips them. The folder:

    sweep.yaml        what was swept (the manifest); a folder holds one sweep
    results.csv       one row per finished point, written as each finishes, sorted once all are done
    timing.csv        wall and CPU time and worker of each point (kept out of results.csv, which is reproducible)
    points/ID.yaml    each point's resolved profile, a profile itself: `hilctl run -p points/ID.yaml`
    logs/ID.mcap      each point's log, unless the sweep ran with no logs

Points run in worker processes (concurrent.futures) or on a Dask cluster; the experiment is the one
`hilctl run` builds (Experiment), and the metrics are report.analyse of its log, or of the same cycles
kept in memory (MemoryLog) when there are no logs.
"""

from __future__ import annotations

import csv
import multiprocessing
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.errors import HilctlError
from hilctl.jit import stretches_cached
from hilctl.log_format import EVENT_KINDS, TIMING_TOPIC
from hilctl.log_reader import LogData
from hilctl.loop import signals_held
from hilctl.profile import (
    LoadedProfile,
    Profile,
)
from hilctl.registry import SWEEP_BACKENDS
from hilctl.sweep_folder import LOGS, TABLE, TIMING, Folder, PointResult, write_table
from hilctl.sweep_plan import Point, Sweep, Task
from hilctl.uncertainty import draw

# --- running one point ----------------------------------------------------------------------------


class MemoryLog:
    """RunLog's interface, keeping the cycles in memory; data() is the LogData that read_log would give
    for the file RunLog writes (same arrays, same layout), so report.analyse gives the same numbers."""

    def __init__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str],
                 lossless: bool = False, extra_topics: tuple[str, ...] = (),
                 records: dict[str, dict[str, str]] | None = None, own_process: bool = False):
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise TypeError("run log metadata must map str to str")
        self.path, self.n_joints = Path(path), int(n_joints)
        self.fields: tuple[str, ...] = CYCLE_FIELDS + (TRUTH_FIELDS if with_truth else ())
        self.metadata = dict(metadata)
        self.start_ns = time.time_ns()  # as RunLog's: when the log was opened (t = 0 of a live view)
        self.failed: BaseException | None = None
        self.dropped = 0
        self.events: list[dict] = []
        self.timing: list[dict] = []
        self._k, self._t = np.zeros(1024, np.int64), np.zeros(1024)
        self._rows = np.zeros((1024, len(self.fields), self.n_joints))
        self._n = 0

    @property
    def cycles_written(self) -> int:
        return self._n

    def write_cycle(self, k: int, t: float, values: np.ndarray) -> None:
        if values.shape != self._rows.shape[1:]:
            raise ValueError(f"write_cycle expects shape {self._rows.shape[1:]}, got {values.shape}")
        self._make_room(1)
        self._k[self._n], self._t[self._n], self._rows[self._n] = k, t, values
        self._n += 1

    def write_cycles(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        if values.shape[1:] != self._rows.shape[1:] or len(k) != len(values) or len(t) != len(values):
            raise ValueError(f"write_cycles expects (N, {', '.join(map(str, self._rows.shape[1:]))}) values and N k, t")
        m = len(values)
        self._make_room(m)
        self._k[self._n:self._n + m], self._t[self._n:self._n + m], self._rows[self._n:self._n + m] = k, t, values
        self._n += m

    def _make_room(self, m: int) -> None:
        while self._n + m > len(self._k):
            grow = len(self._k)
            self._k = np.concatenate([self._k, np.zeros(grow, np.int64)])
            self._t = np.concatenate([self._t, np.zeros(grow)])
            self._rows = np.concatenate([self._rows, np.zeros((grow, *self._rows.shape[1:]))])

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {kind!r}")
        self.events.append({"t": float(t), "kind": kind, "reason": str(reason), "detail": str(detail)})

    def record(self, topic: str, t: float, payload: dict) -> None:
        if topic == TIMING_TOPIC:
            self.timing.append(payload)

    def frame(self, t: float, direction: str, msg) -> None:
        pass  # a sweep keeps no frames

    def writer_thread(self) -> int | None:
        return None  # written on the loop's own thread

    def close(self) -> None:
        pass

    def data(self) -> LogData:
        n = self._n
        # Contiguous per-field arrays, as read_log makes them: numpy's reductions sum in an order that
        # depends on the memory layout, and the metrics must be the same to the last bit.
        fields = {name: np.ascontiguousarray(self._rows[:n, i]) for i, name in enumerate(self.fields)}
        timing = {}
        if self.timing:
            timing = {key: np.array([row.get(key, np.nan) for row in self.timing], float) for key in self.timing[0]}
        return LogData(self.path, dict(self.metadata), self._k[:n].copy(), self._t[:n].copy(), fields,
                       list(self.events), True, timing)


# A local worker stops when the sweep is interrupted: its point ends like a run on Ctrl-C (the log
# closed with the reason) and whatever it is handed next returns at once. SIGINT goes to the whole
# process group on Ctrl-C; the workers ignore it and leave the decision to the sweep's own process.
_worker = {"stopping": False, "running": False}


def _worker_init(profile: str | None = None, sets: tuple[str, ...] = ()) -> None:
    """profile, sets: the sweep's, for a worker started while the sweep is still planned
    (`start_local_workers`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_stop)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="sweep-parent", daemon=True).start()
    if profile is not None:
        _load_kernels(profile, sets)


def _load_kernels(profile: str, sets: tuple[str, ...]) -> None:
    """An experiment of the sweep's profile built and dropped: its kernels loaded from the cache now, not
    by the worker's first point. Only where they are cached (compiling is the first run's helper's work),
    and silently: a profile that does not build is the planning's to tell."""
    from hilctl.experiment import Experiment
    from hilctl.jit import cache_is_cold
    from hilctl.profile import load_profile

    if cache_is_cold():
        return
    try:
        lp = load_profile(profile, list(sets))
        Experiment(lp, lp.profile.controllers[0], compiled_cycles=stretches_cached()).close()
    except Exception:  # noqa: BLE001 - a head start only; the planning reports what is wrong
        pass


def start_local_workers(workers: int, profile: str, sets: list[str]) -> ProcessPoolExecutor:
    """Local worker processes started now, for `run_sweep` to take: a worker's start (a fresh
    interpreter, hilctl's imports, the kernels from the cache) takes about a second, which the sweep's
    planning then overlaps. The caller stops them (`stop_local_workers`) if the sweep does not run."""
    pool = _local_pool(workers, (profile, tuple(sets)))
    with _spawning():
        for _ in range(workers):  # processes are spawned as work arrives: one each
            pool.submit(int)
    return pool


@contextmanager
def _spawning():
    """Around the calls that spawn local workers. SIGINT is blocked while they are made, and so from the
    start in the processes they spawn (a signal mask is inherited), which a Ctrl-C to the process group
    would otherwise interrupt in their interpreter's start, before their initializer could ignore it.
    And the signals are held (`signals_held`): one that another thread takes meanwhile must not interrupt
    a spawn between the new process and the data it waits for on its pipe (it would die with a traceback).
    The sweep's own process decides what a Ctrl-C does, once the calls are made."""
    with signals_held():
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def stop_local_workers(pool: ProcessPoolExecutor) -> None:
    """A pool from `start_local_workers` whose sweep did not take it (the planning failed, nothing was
    left to run): its workers ended now rather than after their head start. Nothing to do for a pool
    that `run_sweep` took: it is shut down and its workers gone."""
    for child in multiprocessing.active_children():
        child.kill()
    pool.shutdown(wait=True, cancel_futures=True)


def _local_pool(workers: int, initargs: tuple = ()) -> ProcessPoolExecutor:
    """Worker processes on this machine (spawned: a fresh interpreter each, nothing inherited)."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init, initargs=initargs)


def _exit_with_parent(parent: int) -> None:
    """A sweep killed outright (SIGKILL) cannot stop its workers, and nothing would read their results:
    they end themselves once it is gone, instead of waiting forever for work."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def _worker_stop(signum, frame) -> None:
    _worker["stopping"] = True
    if _worker["running"]:
        raise KeyboardInterrupt("sweep stopped")


def run_point(task: Task) -> PointResult:
    """Run one point, as `hilctl run` would run its profile, and analyse its log (or its cycles)."""
    from hilctl.experiment import Experiment
    from hilctl.log_reader import read_log
    from hilctl.report import analyse

    point, where = task.point, f"{socket.gethostname()}:{os.getpid()}"
    if _worker["stopping"]:
        return PointResult(point.id, "", "interrupted", True, True, 0, 0.0, {}, 0.0, 0.0, where)
    if point.replay_of is not None:
        from hilctl.replay_sweep import run_replay_point

        return run_replay_point(task, where)
    started, cpu = time.perf_counter(), time.process_time()
    lp = LoadedProfile(profile=Profile.model_validate(point.profile), source=Path(point.source),
                       overridden=point.labels)
    # The points before the stretches are cached run in the loop's Python: the same results to the last bit.
    exp = Experiment(lp, point.controller, compiled_cycles=not task.cached_stretches_only or stretches_cached())
    _worker["running"] = True
    try:
        if task.log_path is None:
            result = exp.run(log_path=Path(f"{point.id}.mcap"), log_type=MemoryLog)
        else:
            # A log left by an interrupted run of this point is replaced (the sweep holds the folder's lock;
            # RunLog creates files exclusively and would refuse it).
            Path(task.log_path).unlink(missing_ok=True)
            result = exp.run(log_path=Path(task.log_path))
    finally:
        _worker["running"] = False
    out = result.outcome
    metrics: dict[str, list[float]] = {}
    if not out.interrupted:
        report = analyse(result.log.data() if task.log_path is None else read_log(task.log_path))
        metrics = {m: v.tolist() for m, v in report.metrics.items()}
        metrics |= {m: v.tolist() for m, v in (report.observer or {}).items()}
    drawn = draw(lp.profile.plant.uncertainty, point.seed, exp.robot.n).values
    return PointResult(point.id, exp.observer_kind, "completed" if not out.fault else out.reason, out.fault,
                       out.interrupted, out.cycles, result.simulated_s, metrics, time.perf_counter() - started,
                       time.process_time() - cpu, where, drawn)



# --- running a sweep ------------------------------------------------------------------------------


@dataclass
class Outcome:
    ran: int = 0
    faulted: int = 0
    simulated_s: float = 0.0
    wall_s: float = 0.0
    interrupted: bool = False


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def run_sweep(sweep: Sweep, folder: Folder, no_logs: bool = False, backend: str = "local",
              workers: int | None = None, address: str | None = None,
              on_result: Callable[[Point, PointResult], None] | None = None,
              pool: ProcessPoolExecutor | None = None) -> Outcome:
    """Run the points not yet finished; each finished point's row is written as it comes back, so an
    interrupted sweep keeps them. Raises KeyboardInterrupt after stopping the workers. pool: local
    workers started ahead (`start_local_workers`), shut down once the points have run on them; whoever
    started it still stops it (`stop_local_workers`) where no point ran."""
    if backend not in SWEEP_BACKENDS:  # an error, never the local backend in its place
        raise HilctlError(f"backend {backend!r}: unknown; expected one of {', '.join(SWEEP_BACKENDS)}")
    todo = [p for p in sweep.points if p.id not in folder.finished]
    by_id = {p.id: p for p in sweep.points}
    outcome = Outcome()
    rows = dict(folder.finished)
    if not no_logs:
        (folder.path / LOGS).mkdir(exist_ok=True)
    # Local workers leave missing stretches to the first run's helper (hilctl.cli_app.compiled_on_two_cores)
    # rather than each compile them at once.
    from_cache = backend == "local" and not stretches_cached()
    tasks = [Task(p, None if no_logs else str((folder.path / LOGS / f"{p.id}.mcap").resolve()), from_cache)
             for p in todo]
    started = time.perf_counter()
    with open(folder.path / TABLE, "a", encoding="utf-8", newline="") as table, \
            open(folder.path / TIMING, "a", encoding="utf-8", newline="") as timing:
        table_csv, timing_csv = csv.writer(table, lineterminator="\n"), csv.writer(timing, lineterminator="\n")
        if timing.tell() == 0:
            timing_csv.writerow(["point", "wall_s", "cpu_s", "simulated_s", "worker"])

        def record(result: PointResult) -> None:
            if result.interrupted or result.id in rows:
                return
            point = by_id[result.id]
            row = result.row(point, len(sweep.joints), sweep.draws)
            # Written and counted as one step: a Ctrl-C between the row and `rows` would have the row
            # recorded again by the interrupted sweep's last look at its finished points.
            with signals_held():
                table_csv.writerow(row)
                table.flush()
                timing_csv.writerow([result.id, f"{result.wall_s:.3f}", f"{result.cpu_s:.3f}",
                                     repr(result.simulated_s), result.worker])
                timing.flush()
                rows[result.id] = row
            outcome.ran += 1
            outcome.faulted += result.fault
            outcome.simulated_s += result.simulated_s
            if on_result is not None:
                on_result(point, result)

        try:
            if tasks:
                if backend == "dask":
                    _run_dask(tasks, workers, address, record)
                else:
                    _run_local(tasks, pool or _local_pool(min(workers or default_workers(), len(tasks))), record)
        except KeyboardInterrupt:
            outcome.interrupted = True
            raise
        finally:
            outcome.wall_s = time.perf_counter() - started
    # Every point is done: the table in the sweep's own order, the same for the same sweep.
    if len(rows) == len(sweep.points):
        write_table(folder.path / TABLE, folder.header, sorted(rows.values(), key=lambda r: by_id[r[0]].index))
    return outcome


def _run_local(tasks: list[Task], pool: ProcessPoolExecutor, record: Callable[[PointResult], None]) -> None:
    futures = []
    try:
        with _spawning():  # a Ctrl-C held meanwhile surfaces as it ends: handled below like any other
            futures = [pool.submit(run_point, t) for t in tasks]
        for future in as_completed(futures):
            record(future.result())
    except KeyboardInterrupt:
        for f in futures:
            f.cancel()
        for child in multiprocessing.active_children():
            try:
                os.kill(child.pid, signal.SIGTERM)  # each ends its point like a run on Ctrl-C
            except ProcessLookupError:
                pass
        pool.shutdown(wait=True, cancel_futures=True)
        for f in futures:  # points that finished while the others were stopping are kept
            if f.done() and not f.cancelled() and f.exception() is None:
                record(f.result())
        raise
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _ignore_interrupts() -> None:
    """On a local Dask cluster's workers: Ctrl-C reaches them too (one process group), and the sweep's
    own process handles it by closing the cluster."""
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the worker's main thread: it cannot be told, and keeps the default
        pass


def _quiet_teardown() -> None:
    """Dask's own logs, in this process or a worker's, from now on only what is critical."""
    import logging

    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def _run_dask(tasks: list[Task], workers: int | None, address: str | None,
              record: Callable[[PointResult], None]) -> None:
    """Dask distributed: the scheduler at `address`, or a local cluster of worker processes."""
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError:
        raise HilctlError("--backend dask needs Dask distributed: pip install 'hilctl[cluster]'") from None
    import logging

    if address is not None:
        try:
            client = Client(address, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            raise HilctlError(f"--address {address}: cannot reach a Dask scheduler ({exc})") from None
        cluster = None
    else:
        n = min(workers or default_workers(), len(tasks))
        # Quiet, and no dashboard: Dask's scheduler logs at INFO into hilctl's stderr handler (dozens of
        # lines), and always starts an HTTP server, by default on port 8787; here on an ephemeral port of
        # the loopback interface, serving only its health routes.
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.ERROR)
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                               silence_logs=logging.ERROR)
        client = Client(cluster)
        client.wait_for_workers(n)
        client.run(_ignore_interrupts)
    try:
        futures = [client.submit(run_point, t, key=f"hilctl-point-{t.point.id}", pure=False) for t in tasks]
        try:
            for future in dask_completed(futures):
                record(future.result())
        except KeyboardInterrupt:
            client.cancel(futures)
            raise
    finally:
        if cluster is not None:
            # Shutting down, a worker's heartbeat can reach the scheduler just as it closes and be logged as
            # an ERROR with a traceback: no point's failure (those come back as results), only teardown.
            try:
                client.run(_quiet_teardown)
            except Exception:  # noqa: BLE001 - a worker already gone has nothing left to say
                pass
            _quiet_teardown()
        client.close()
        if cluster is not None:
            cluster.close()
