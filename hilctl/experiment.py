"""Builds an experiment from a validated profile and runs it: the one library call behind `hilctl run`."""

from __future__ import annotations

import gc
import json
import os
import pickle
import platform
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pinocchio as pin
import yaml

import hilctl
from hilctl import observers as obs
from hilctl import seams
from hilctl.builders import load_robot, make_controller, make_observer, make_plant, make_trajectory, per_joint
from hilctl.canrun import EMULATE_MODES, CanSession, bus_load, injected_faults, make_driver, start_emulator
from hilctl.clock import PacedClock, RealTimeClock, SimClock, tune_for_realtime, untune
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.driver import DriverError, MotorConfigMismatch
from hilctl.errors import HilctlError, LogError, ProfileError, RunLogFailed
from hilctl.lockstep import LockstepClock, SteppedTime
from hilctl.log import LogExists, RunLog
from hilctl.log_format import TIMING_TOPIC, TORQUE_LAG
from hilctl.loop import LoopOutcome, LoopParts, compile_kernels, run_loop, signals_held
from hilctl.model import Robot
from hilctl.plants import PlantKind, plant_kind
from hilctl.profile import YAML_DUMPER, LoadedProfile
from hilctl.safety import Shaper, Supervisor
from hilctl.sim_cycles import CompiledCycles
from hilctl.stats import JointSummary, RunStats
from hilctl.trajectory import BlendFromPose
from hilctl.uncertainty import draw

GIL_SWITCH_S = 1e-3  # measured on the 2-core VM, 400 Hz: 100 µs thrashes (compute p50 ×2.5), 1 ms is best


@dataclass
class RunResult:
    profile_name: str
    controller: str
    observer: str
    log_path: Path
    outcome: LoopOutcome
    summary: JointSummary
    joint_names: tuple[str, ...]
    with_truth: bool
    transient_s: float
    wall_s: float
    simulated_s: float
    replies: object = None  # CAN runs: hilctl.plants.can.ReplyCounts
    notes: list[str] = field(default_factory=list)  # what real-time tuning could not do
    log: seams.Log | None = None  # what wrote the log (a RunLog, or the in-memory log of a sweep without logs)


def log_path_for(log_dir: Path, profile_name: str, controller: str, now: datetime) -> Path:
    """The first free time-stamped name. Only a guess: RunLog creates the file exclusively, and the
    loser of a race for a name asks again (the winner's file now takes that name)."""
    stem = f"{now:%Y%m%d-%H%M%S}-{profile_name[:120]}-{controller}"  # a name must fit NAME_MAX
    path, i = log_dir / f"{stem}.mcap", 2
    while os.path.lexists(path):  # a dangling link counts as taken: it is never written through
        path, i = log_dir / f"{stem}-{i}.mcap", i + 1
    return path


def writable_log_dir(lp: LoadedProfile) -> Path:
    """log.dir, created if need be and probed with a real (nameless) file: fail before the bus is opened
    or anyone is asked for consent, not after."""
    folder = Path(lp.profile.log.dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        why = "it is not a directory" if isinstance(exc, FileExistsError) else exc.strerror or str(exc)
        raise LogError(f"{lp.where('log.dir')}: cannot write logs in {folder}: {why}") from None
    return folder


def run_metadata(lp: LoadedProfile, controller: str, observer: str, robot: Robot,
                 tau_max: np.ndarray) -> dict[str, str]:
    resolved = lp.profile.model_copy(deep=True)
    resolved.controllers = [controller]
    resolved.observer.kind = observer
    return {
        "profile_name": lp.source.stem,
        "profile_source": str(lp.source),
        # libyaml's emitter where PyYAML has it: the same text, a third of the time (a sweep writes one a point).
        "profile": yaml.dump(resolved.model_dump(mode="json"), Dumper=YAML_DUMPER, sort_keys=False),
        "controller": controller,
        "observer": observer,
        "seed": str(lp.profile.seed),
        "rate_hz": repr(lp.profile.rate_hz),
        "duration_s": repr(lp.profile.duration_s),
        "plant": lp.profile.plant.kind,
        "joint_names": ",".join(robot.joint_names),
        "torque_limit": ",".join(repr(float(x)) for x in tau_max),
        "transient_s": repr(lp.profile.transient_s),
        # The model's values drawn for this seed (plant.uncertainty distributions), JSON; {} if none.
        "drawn": json.dumps(draw(lp.profile.plant.uncertainty, lp.profile.seed, robot.n).values),
        "hilctl_version": hilctl.__version__,
        "pinocchio_version": pin.__version__,
        "numpy_version": np.__version__,
        "python_version": platform.python_version(),
        "command": " ".join(sys.argv),
    }


def compile_beside(lp: LoadedProfile, stretches_only: bool = False) -> subprocess.Popen:
    """The first run after an install compiles its kernels: all but the observer's in a second process
    (started now: `compile_helper`), while this one starts with the observer's, the longest (an EKF-ESO's
    ≈ 9 s). An Experiment compiles its observer's kernels first and builds its plant last, so it finds the
    others in the cache; were the helper slower, this process compiles them itself, and nothing waits for
    it. The caller ends it once its experiments are built, by closing its stdin (`then_stretches` first:
    it compiles a simulation's stretches after that, and ends when they are cached); so does this
    process's death, however it comes. stretches_only: none of the first part (a command that compiled
    everything itself).

    Its own session, output discarded: a Ctrl-C meant for the run neither reaches it nor prints from it."""
    helper = subprocess.Popen(
        [sys.executable, "-c", "import sys; del sys.path[0]; "  # not the working directory's modules
                               "from hilctl.experiment import compile_helper; compile_helper()"],
        stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        helper.stdin.write(pickle.dumps((lp, stretches_only)))
        helper.stdin.flush()
    except OSError:  # it died at once: this process compiles everything itself
        pass
    return helper


THEN_STRETCHES = b"then the stretches\n"  # what a command that leaves them to its helper writes last


def then_stretches(helper: subprocess.Popen) -> None:
    """Let the helper go on, once its own kernels are cached, to compile the simulation's stretches
    (hilctl.sim_cycles): they link every observer's kernels, the command's too, which are cached by now. It
    ends by itself when they are; the command does not wait for it."""
    try:
        helper.stdin.write(THEN_STRETCHES)
        helper.stdin.close()
    except OSError:  # it is gone: the next run compiles them
        pass


def compile_helper() -> None:
    """`compile_beside`'s process: the profile from stdin, then its kernels; it ends at stdin's end, unless
    told `then_stretches`, after which it finishes those and ends."""
    lp, stretches_only = pickle.load(sys.stdin.buffer)

    def end_with_stdin() -> None:
        if sys.stdin.buffer.readline() != THEN_STRETCHES:
            os._exit(0)

    told = threading.Thread(target=end_with_stdin, name="compile-helper-stdin", daemon=True)
    told.start()
    if not stretches_only:
        compile_without_observer(lp)
    told.join()  # the command's word, or its end (which ends this process)
    os.nice(10)  # beside the command's run from here on: the run comes first
    Experiment(lp, lp.profile.controllers[0]).close()


def compile_without_observer(lp: LoadedProfile) -> None:
    """Compile (or load) the kernels of the profile's first strategy, its observer's aside: building the
    Experiment runs each once. Not the compiled stretches (hilctl.sim_cycles), which link every observer's
    kernels, the EKF-ESO's too: the helper's last step, once the command has compiled its observer's."""
    profile = lp.profile.model_copy(deep=True)
    profile.observer.kind = "none"
    Experiment(LoadedProfile(profile=profile, source=lp.source, overridden=lp.overridden),
               profile.controllers[0], compiled_cycles=False).close()


class Experiment:
    """One run of one strategy, built and checked from the profile before anything starts.

    A CAN run opens its bus (or its emulated arm) in connect(), so that the CLI can show the
    preflight and ask for consent before run() enables torque."""

    def __init__(self, lp: LoadedProfile, controller: str, emulate: bool | str = False,
                 interface: str | None = None, channel: str | None = None, paced: bool = False,
                 trajectory: seams.Trajectory | None = None, early_emulator: bool = True,
                 compiled_cycles: bool = True):
        """emulate: False (the profile's bus), True (an emulated arm in its own process; in this one on
        `interface` virtual), or one of hilctl.canrun.EMULATE_MODES. paced: a simulation runs at the wall
        clock's pace (a live view) instead of as fast as it can. trajectory: a reference to follow instead
        of the profile's (an identification's excitation), with `sample(t)` and `start_from(q0)`.
        early_emulator: an emulated arm in its own process starts now, its start-up beside this one's
        loading of the kernels, rather than at connect() (a CLI with several runs starts the first only).
        compiled_cycles: False runs every cycle in the loop's Python, even where hilctl.sim_cycles could
        run them compiled (the tests that hold the two together)."""
        p = lp.profile
        self.lp, self.controller = lp, controller
        self.plant_kind: PlantKind = (kind := plant_kind(lp))
        if emulate is True:
            emulate = "thread" if interface == "virtual" else "process"
        if emulate and emulate not in EMULATE_MODES:
            raise HilctlError(f"unknown emulation {emulate!r}; one of {', '.join(EMULATE_MODES)}")
        self.emulate, self.interface, self.channel = emulate or None, interface, channel
        self.time = SteppedTime() if emulate == "lockstep" else None
        self.dt = 1.0 / p.rate_hz
        self.n_cycles = max(1, round(p.duration_s * p.rate_hz))
        self.robot = robot = load_robot(lp)
        n, limits = robot.n, robot.limits
        self.observer_kind = p.observer_for(controller)
        self.tau_max = tau_max = (limits.tau_max if p.safety.torque_limit is None
                                  else per_joint(lp, "safety.torque_limit", n))
        self.stats = RunStats(n, p.transient_s)
        if trajectory is None:
            trajectory = make_trajectory(lp, n)
            if p.trajectory.relative and p.trajectory.blend_s <= 0:
                raise ProfileError(f"{lp.where('trajectory.relative')}: a trajectory relative to the start pose "
                                   "needs trajectory.blend_s > 0")
            if p.trajectory.blend_s > 0:
                trajectory = BlendFromPose(trajectory, p.trajectory.blend_s, p.trajectory.relative)
        self.session = None
        self._emulator = None
        self.consented = False  # set by whoever showed the preflight and got consent
        if kind.on_bus:
            self.host = make_driver(lp, n)
            self.bus_load = bus_load(lp, self.host)
            if emulate:
                injected_faults(lp, n)  # checked now, with the rest of the profile
        if kind.paced:
            clock = RealTimeClock(self.dt) if self.time is None else LockstepClock(self.dt, self.time)
        else:
            clock = PacedClock(self.dt) if paced else SimClock(self.dt)
        self.paced = paced and not kind.paced
        # The log's topics beyond /hil/cycle and /hil/events (a live view serves the same ones).
        self.extra_topics = kind.log_topics + ((TIMING_TOPIC,) if self.paced else ())
        self.live = None  # a hilctl.live.LiveServer, set by the caller: the run is served to viewers too
        self.parts = dict(
            observer=make_observer(self.observer_kind, p, robot, self.dt),
            controller=make_controller(controller, lp, robot),
            shaper=Shaper(tau_max, limits.q_min, limits.q_max, limits.v_max, self.dt, p.safety.torque_rate_limit),
            supervisor=Supervisor(limits.q_min, limits.q_max, limits.v_max, p.safety.position_margin,
                                  p.safety.velocity_margin, p.safety.max_tracking_error,
                                  p.safety.max_stale_cycles, p.safety.max_consecutive_overruns,
                                  p.safety.max_missed_periods),
            trajectory=trajectory,
            clock=clock,
            stats=self.stats,
            inertia_times=obs.NominalDynamics(robot.nominal).inertia_times,
            n_cycles=self.n_cycles,
        )
        parts = self.parts
        # An emulated arm in a process of its own starts now: its start-up overlaps the kernels' loading.
        self._emulator = start_emulator(lp, interface, channel, n) if emulate == "process" and early_emulator else None
        try:
            compile_kernels(parts["observer"], trajectory, parts["controller"], parts["supervisor"], parts["shaper"],
                            parts["inertia_times"], robot.n)
            # Built after the kernels: on a first run its own may be compiling meanwhile beside this process
            # (compile_beside).
            self.plant: seams.Plant | None = make_plant(lp, robot, self.dt) if kind.from_profile else None
            self.stretches = None if self.plant is None or not compiled_cycles else CompiledCycles.of(
                self.plant, parts["observer"], parts["controller"], trajectory, parts["shaper"], parts["supervisor"],
                self.stats, clock)
        except BaseException:
            self.close()
            raise
        self.log_dir = Path(p.log.dir)

    @property
    def log_fields(self) -> tuple[str, ...]:
        """The /hil/cycle fields of this run's log, known before a CAN run connects (an emulated arm
        reports its ground truth, hardware has none)."""
        truth = self.plant.has_truth if self.plant is not None else bool(self.emulate)
        return CYCLE_FIELDS + (TRUTH_FIELDS if truth else ())

    def connect(self) -> CanSession:
        """Open the bus (and start the emulated arm); nothing is enabled yet."""
        if self.session is None:
            process, self._emulator = self._emulator, None  # the session's from here on
            self.session = CanSession(self.lp, self.robot, self.host, self.emulate, self.interface, self.channel,
                                      self.time, process)
            self.plant = self.session.plant
        return self.session

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
        if self._emulator is not None:
            self._emulator.close()
            self._emulator = None

    def run(self, progress: Callable[[int], None] | None = None, log_path: Path | None = None,
            log_type: seams.LogFactory = RunLog) -> RunResult:
        """log_path: where the log goes (default: a new time-stamped name in log.dir); log_type: what
        writes it, RunLog or anything with its interface (a sweep's in-memory log)."""
        lp, p = self.lp, self.lp.profile
        kind = self.plant_kind
        if kind.on_bus:
            self.connect()
            if self.session.needs_consent and not self.consented:
                self.close()
                raise HilctlError("torque on a real bus needs the preflight and consent first (hilctl run)")
        now = datetime.now(timezone.utc)
        started = time.perf_counter()
        metadata = run_metadata(lp, self.controller, self.observer_kind, self.robot, self.tau_max)
        records = {}
        if kind.on_bus:
            metadata |= {"bus": self.session.describe(), "driver": p.driver.name,
                         "bus_load": f"{self.bus_load:.3f}", "emulated": str(bool(self.emulate)).lower(),
                         "emulator": self.emulate or "none"}
            try:  # before any enable frame: the motors' watchdogs set, their configuration checked
                motors = self.session.motor_config()
            except MotorConfigMismatch:  # not the profile's arm: refused before anything is logged
                self.close()
                raise
            except DriverError:  # silent motors: the bring-up meets it again, a fault in the log
                motors = []
            except BaseException:
                self.close()
                raise
            records["motors"] = {"joints": motors_json(self.robot.joint_names, motors)}
        # What the observer was fed each cycle, for `hilctl replay`: q_meas of the cycle and tau_applied
        # this many logged cycles before (zero before the first).
        metadata[TORQUE_LAG] = str(self.plant.torque_lag)
        # A run on the wall clock writes its log from a process of its own: a writer thread would take the
        # interpreter from the loop in the middle of its cycles.
        realtime = self.parts["clock"].realtime
        log = None
        try:
            with signals_held():  # a Ctrl-C waits until the log exists whole, then ends it below
                for _ in range(100):
                    path = log_path or log_path_for(self.log_dir, lp.source.stem, self.controller, now)
                    try:
                        log = log_type(path, self.robot.n, self.plant.has_truth, metadata, lossless=kind.lossless_log,
                                       extra_topics=self.extra_topics, records=records, own_process=realtime)
                        break
                    except LogExists:
                        if log_path is not None:
                            raise
                else:
                    raise LogError(f"cannot write a log in {self.log_dir}: 100 names in a row were taken")
        except BaseException as exc:
            if log is not None:  # created, and the interrupt came with it: a whole log that says so
                with signals_held():
                    why = f"interrupted ({exc or 'Ctrl-C'})" if isinstance(exc, KeyboardInterrupt) else "not started"
                    log.event(0.0, "stop", f"{why} before the run started", "0 cycles")
                    close_log(log, None)
            self.close()  # nothing was enabled yet; release the bus and the emulated arm
            raise
        run_log = log
        if self.live is not None:
            log = self.live.tee(run_log)  # from here on events, timing and frames reach the viewers too
        notes: list[str] = []
        outcome: LoopOutcome | None = None
        switch_interval = sys.getswitchinterval()
        try:
            if kind.on_bus:
                self.session.transport.sink = log.frame

            def tune() -> None:
                notes.extend(tune_for_realtime(p.realtime.priority, p.realtime.cpu, self.session.realtime_threads(),
                                               tuple(filter(None, [run_log.writer_thread()]))))
                for note in notes:
                    log.event(0.0, "info", "real-time", note)
                if p.realtime.gc_freeze:
                    gc.collect()
                    gc.freeze()
                    gc.disable()
                # Python hands the GIL between threads every 5 ms by default: longer than a period. The
                # bus reader and the log writer must give it back within a fraction of one.
                sys.setswitchinterval(GIL_SWITCH_S)

            # A live view's tee takes its cycles one by one: no compiled stretches then.
            stretches = self.stretches if self.live is None else None
            outcome = run_loop(LoopParts(log=log, plant=self.plant, stretches=stretches, **self.parts), progress,
                               prepare=tune if realtime else None)
        finally:
            with signals_held():  # a Ctrl-C now would leave the log unfinished
                if realtime:
                    gc.enable()
                    gc.unfreeze()
                    untune()
                    sys.setswitchinterval(switch_interval)
                if kind.on_bus:
                    counts = self.session.transport.counts
                    stopped_at = 0.0 if outcome is None else outcome.cycles * self.dt
                    log.event(stopped_at, "info", "replies",
                              f"expected {counts.expected}, missing {counts.missing}, late {counts.late}, "
                              f"malformed {counts.malformed}, foreign {counts.foreign}, "
                              f"send retries {counts.send_retries}")
                    voltages = self.session.plant.bus_voltage
                    if voltages:  # motors that report it (Mini Cheetah 7-byte replies): its range over the run
                        log.event(stopped_at, "info", "bus voltage", ", ".join(
                            f"joint {j + 1} {lo:.1f}–{hi:.1f} V" for j, (lo, hi) in sorted(voltages.items())))
                    self.session.transport.sink = None
                    self.close()
                close_log(run_log, outcome)
        return RunResult(
            profile_name=lp.source.stem,
            controller=self.controller,
            observer=self.observer_kind,
            log_path=path,
            outcome=outcome,
            summary=self.stats.summary(),
            joint_names=self.robot.joint_names,
            with_truth=self.plant.has_truth,
            transient_s=p.transient_s,
            wall_s=time.perf_counter() - started,
            simulated_s=outcome.cycles * self.dt,
            replies=self.session.transport.counts if kind.on_bus else None,
            notes=notes,
            log=run_log,
        )


def close_log(log: RunLog, outcome: LoopOutcome | None) -> None:
    """Close the run's log; if it could not be written, say how the run ended too (the log cannot)."""
    try:
        log.close()
    except LogError as exc:
        if outcome is None:
            raise
        if not outcome.fault:
            ended = "the run completed"
        elif outcome.reason.startswith("log writer failed"):
            ended = "the run was stopped"
        else:
            ended = f"the run was stopped ({outcome.reason})"
        raise RunLogFailed(f"{exc}; {ended} after {outcome.cycles} cycles; the log keeps what was written "
                           "before the failure") from None


def motors_json(joint_names, motors: list[dict]) -> str:
    """The `motors` record's `joints`: one object per joint, its index (1-based), name and configuration."""
    import json

    return json.dumps([{"index": j + 1, "name": name, "config": motors[j] if j < len(motors) else {}}
                       for j, name in enumerate(joint_names)])
