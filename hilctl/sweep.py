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
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import signal
import socket
import threading
import time
import typing
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

import hilctl
from hilctl.controllers import PRESETS
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.errors import HilctlError, ProfileError
from hilctl.log import EVENT_KINDS, TIMING_TOPIC, LogData
from hilctl.model import BUILTIN_MODELS
from hilctl.profile import (
    LoadedProfile,
    Profile,
    Section,
    load_profile,
    load_yaml,
    parse_override,
    read_yaml_mapping,
)
from hilctl.report import METRICS, OBSERVER_METRICS

MANIFEST, TABLE, TIMING, POINTS, LOGS = "sweep.yaml", "results.csv", "timing.csv", "points", "logs"
# Keys a sweep sets itself, or must not vary: seeds and strategies are axes of their own, logs go
# into the sweep's folder, and a sweep never drives hardware.
RESERVED = {"seed": "--seeds", "controllers": "--controller", "log": None, "plant.kind": None}
SIGNIFICANT = 6  # random values are rounded to this many significant digits: readable, and exact in YAML


# --- what to sweep --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Distribution:
    """A random parameter: uniform or log-uniform in [lo, hi], or an integer in lo..hi."""

    kind: str  # "uniform", "loguniform" or "int"
    lo: float
    hi: float

    def draw(self, rng: np.random.Generator) -> float | int:
        if self.kind == "int":
            return int(rng.integers(int(self.lo), int(self.hi) + 1))
        x = rng.uniform(self.lo, self.hi) if self.kind == "uniform" else \
            math.exp(rng.uniform(math.log(self.lo), math.log(self.hi)))
        return float(f"{x:.{SIGNIFICANT}g}")

    def text(self) -> str:
        return f"{self.kind}:{self.lo:g}:{self.hi:g}"


@dataclass
class SweepSpec:
    """A sweep as asked for, by the command line and/or a sweep file. `labels` name where each swept
    key came from, for error messages ("--grid a.b=1,2" or "sweep.yaml: grid.a.b")."""

    profile: str = "sim"
    sets: list[str] = field(default_factory=list)  # --set texts, KEY=VALUE
    file_sets: dict[str, Any] = field(default_factory=dict)  # a sweep file's `set:` mapping
    grid: dict[str, list] = field(default_factory=dict)
    random: dict[str, Distribution] = field(default_factory=dict)
    samples: int = 0
    sample_seed: int = 0
    seeds: list[int] | None = None  # None: the profile's seed
    controllers: list[str] | None = None  # None: the profile's
    duration_s: float | None = None
    labels: dict[str, str] = field(default_factory=dict)
    source: Path | None = None  # the sweep file


def parse_grid(text: str) -> tuple[str, list]:
    """'a.b=1,2,3' → ('a.b', [1, 2, 3]); the values are parsed as a YAML list, so '[1,2],[3,4]' works."""
    key, sep, raw = text.partition("=")
    label = f"--grid {text}"
    if not sep or not key.strip():
        raise ProfileError(f"{label}: expected KEY=V1,V2,…, e.g. --grid observer.eso.omega0=8,20,50")
    try:
        values = load_yaml(f"[{raw}]", label)
    except ProfileError as exc:
        if "malformed YAML" not in str(exc):
            raise
        raise ProfileError(f"{label}: malformed value list (values are YAML, separated by commas)") from None
    if not values:
        raise ProfileError(f"{label}: empty value list")
    return key.strip(), values


def parse_distribution(text: str, label: str) -> Distribution:
    """'uniform:LO:HI', 'loguniform:LO:HI' or 'int:LO:HI'."""
    kind, *bounds = text.strip().split(":")
    usage = "expected uniform:LO:HI, loguniform:LO:HI or int:LO:HI"
    if kind not in ("uniform", "loguniform", "int") or len(bounds) != 2:
        raise ProfileError(f"{label}: {usage}")
    try:
        lo, hi = (int(b) if kind == "int" else float(b) for b in bounds)
    except ValueError:
        raise ProfileError(f"{label}: bounds must be {'integers' if kind == 'int' else 'numbers'}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi or (kind != "int" and lo == hi):
        raise ProfileError(f"{label}: needs LO < HI")
    if kind == "loguniform" and lo <= 0:
        raise ProfileError(f"{label}: a log-uniform range needs LO > 0")
    return Distribution(kind, lo, hi)


def parse_random(text: str) -> tuple[str, Distribution]:
    key, sep, raw = text.partition("=")
    label = f"--random {text}"
    if not sep or not key.strip():
        raise ProfileError(f"{label}: expected KEY=uniform:LO:HI, e.g. --random controller.reaching.k=uniform:5:20")
    return key.strip(), parse_distribution(raw, label)


def parse_seeds(value: int | str | list, label: str) -> list[int]:
    """N (seeds 0 … N−1), 'A..B' (A to B inclusive), or a list 'a,b,c'."""
    try:
        if isinstance(value, bool):
            raise ValueError
        if isinstance(value, int):
            if value < 1:
                raise ProfileError(f"{label}: the number of seeds must be at least 1")
            seeds = list(range(value))
        elif isinstance(value, list):
            seeds = [int(s) for s in value if not isinstance(s, bool)]
            if len(seeds) != len(value) or any(s != v for s, v in zip(seeds, value, strict=True)):
                raise ValueError
        elif ".." in value:
            a, b = (int(x) for x in value.split(".."))
            seeds = list(range(a, b + 1))
        elif "," in value:
            seeds = [int(x) for x in value.split(",") if x.strip()]
        else:
            return parse_seeds(int(value), label)
    except (ValueError, TypeError):
        raise ProfileError(f"{label}: expected a count N (seeds 0…N−1), a range A..B or a list a,b,c") from None
    if not seeds:
        raise ProfileError(f"{label}: no seeds")
    if min(seeds) < 0:
        raise ProfileError(f"{label}: seeds must be ≥ 0")
    if len(set(seeds)) != len(seeds):
        raise ProfileError(f"{label}: a seed is given twice")
    return seeds


class _RandomFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    samples: int = Field(ge=1)
    seed: int = Field(0, ge=0)
    params: dict[str, str] = Field(min_length=1)


class _SweepFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    profile: str | None = None
    controllers: list[str] | None = None
    seeds: int | str | list[int] | None = None
    duration_s: float | None = None
    set: dict[str, Any] = {}
    grid: dict[str, list[Any]] = {}
    random: _RandomFile | None = None


def read_sweep_file(path: Path) -> SweepSpec:
    """A sweep in YAML: profile, controllers, seeds, duration_s, set (dotted keys), grid (key: [values])
    and random (samples, seed, params: {key: 'uniform:LO:HI'})."""
    data = read_yaml_mapping(path, "a sweep file")
    try:
        f = _SweepFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        raise ProfileError(f"{path}: {key}: {msg}") from None
    spec = SweepSpec(source=path, file_sets=dict(f.set), duration_s=f.duration_s, controllers=f.controllers)
    if f.controllers is not None:
        spec.labels["controllers"] = f"{path}: controllers"
    if f.profile is not None:
        beside = path.parent / f.profile
        spec.profile = str(beside) if beside.suffix in (".yaml", ".yml") and beside.is_file() else f.profile
    for key, values in f.grid.items():
        if not values:
            raise ProfileError(f"{path}: grid.{key}: empty value list")
        spec.grid[key], spec.labels[key] = values, f"{path}: grid.{key}"
    if f.random is not None:
        spec.samples, spec.sample_seed = f.random.samples, f.random.seed
        for key, text in f.random.params.items():
            label = f"{path}: random.params.{key}"
            spec.random[key], spec.labels[key] = parse_distribution(text, label), label
    if f.seeds is not None:
        spec.seeds = parse_seeds(f.seeds, f"{path}: seeds")
    for key in f.set:
        spec.labels.setdefault(key, f"{path}: set.{key}")
    return spec


def check_key(key: str, label: str) -> None:
    """A swept key must name a profile key (the dict-valued ones, such as driver.params, take any key)."""
    reserved = next((r for r in RESERVED if key == r or key.startswith(r + ".")), None)
    if reserved is not None:
        instead = RESERVED[reserved]
        raise ProfileError(f"{label}: {key} cannot be swept" + (f"; use {instead}" if instead else ""))
    model: type[BaseModel] = Profile
    parts = key.split(".")
    for i, part in enumerate(parts):
        here = ".".join(parts[: i + 1])
        found = model.model_fields.get(part)
        if found is None:
            raise ProfileError(f"{label}: unknown key {here} (known there: {', '.join(model.model_fields)})")
        ann = found.annotation
        if isinstance(ann, type) and issubclass(ann, Section):
            model = ann
        elif i < len(parts) - 1 and not (ann is dict or typing.get_origin(ann) is dict):
            raise ProfileError(f"{label}: {here} is a value, not a section")
        else:
            return


# --- the points -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Point:
    """One run of a sweep. `profile` is the resolved profile (as JSON-able data) with its one strategy
    and its seed; `source` is the profile file it came from (relative URDF paths, the run's name)."""

    index: int
    id: str
    controller: str
    seed: int
    params: dict[str, Any]  # swept key → its resolved value
    profile: dict
    source: str
    labels: dict[str, str]  # key → where it was set, for errors raised while building the run


@dataclass
class Sweep:
    spec: SweepSpec
    points: list[Point]
    params: list[str]  # swept keys, in the order given (grid first, then random)
    controllers: list[str]
    seeds: list[int]
    joints: list[str]
    source: Path  # the profile
    id: str
    log_dir: Path  # the profile's log.dir, where the sweep's folder goes by default

    @property
    def default_folder(self) -> Path:
        return self.log_dir / f"sweep-{self.source.stem}-{self.id}"


def _dotted(data: dict, key: str) -> Any:
    for part in key.split("."):
        data = data[part] if isinstance(data, dict) and part in data else None
    return data


def point_id(profile: dict) -> str:
    """A stable hash of what decides the run's numbers: everything but where it logs and its description."""
    identity = {k: v for k, v in profile.items() if k not in ("log", "description")}
    return hashlib.sha256(json.dumps(identity, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:12]


def _combinations(spec: SweepSpec) -> list[dict[str, Any]]:
    """Every grid combination with every random sample: [{key: value}]."""
    grid = [dict(zip(spec.grid, values, strict=True)) for values in itertools.product(*spec.grid.values())]
    if not spec.random:
        return grid
    rng = np.random.default_rng(spec.sample_seed)
    keys = sorted(spec.random)  # draws do not depend on the order the keys were given in
    samples = [{k: spec.random[k].draw(rng) for k in keys} for _ in range(spec.samples)]
    return [{**g, **s} for g in grid for s in samples]


MAX_POINTS = 2000  # the default of --max-points: past it a sweep is refused before it is even planned
# A point's wall time on one core, for the estimate printed at the start: measured on the 2-core
# development machine (a 10 s, 1 kHz sim point in ≈ 2.3 s with its start-up).
POINT_S, CYCLE_S = 0.3, 2e-4


def count_points(spec: SweepSpec) -> int | None:
    """The points a spec gives, from its axes alone (None while the profile's strategies are unknown)."""
    combos = math.prod(len(v) for v in spec.grid.values()) * (spec.samples if spec.random else 1)
    if spec.controllers is None:
        return None
    return combos * len(spec.controllers) * (len(spec.seeds) if spec.seeds is not None else 1)


def estimate_s(sweep: Sweep, todo: int, workers: int) -> float:
    """Wall time of the points left to run, roughly (see POINT_S, CYCLE_S)."""
    p = sweep.points[0].profile
    per_point = POINT_S + CYCLE_S * p["duration_s"] * p["rate_hz"]
    return per_point * math.ceil(todo / max(1, workers))


def _refuse_if_large(n: int, max_points: int, spec: SweepSpec) -> None:
    del spec
    if n > max_points:
        raise ProfileError(f"the sweep has {n:,} points, over the limit of {max_points:,} (--max-points): "
                           "sweep fewer values or seeds, or raise the limit if you mean it")


def plan(spec: SweepSpec, max_points: int = MAX_POINTS) -> Sweep:
    """Expand and check every point before anything runs: an unknown key, a bad value or two points
    that are the same run is a ProfileError naming the option or the file and key."""
    from hilctl.experiment import Experiment

    # Before expanding: each combination loads a profile and builds a robot, and 10⁴ of them take minutes.
    combos = math.prod(len(v) for v in spec.grid.values()) * (spec.samples if spec.random else 1)
    _refuse_if_large(count_points(spec) or combos * (len(spec.seeds) if spec.seeds else 1), max_points, spec)
    overlap = sorted(set(spec.grid) & set(spec.random))
    if overlap:
        raise ProfileError(f"{spec.labels[overlap[0]]}: {overlap[0]} is both on the grid and random")
    if spec.random and spec.samples < 1:
        raise ProfileError(f"{spec.labels[next(iter(spec.random))]}: random parameters need --samples ≥ 1")
    set_keys = set(spec.file_sets) | {".".join(parse_override(s)[0]) for s in spec.sets}
    for key in [*spec.grid, *spec.random]:
        check_key(key, spec.labels[key])
        if key in set_keys:
            raise ProfileError(f"{spec.labels[key]}: {key} is swept and also set (--set or set:)")
    params = [*spec.grid, *spec.random]
    points: list[Point] = []
    seen: dict[str, Point] = {}
    joints: list[str] = []
    resolved_combos = []
    for combo in _combinations(spec):
        options = {k: (spec.labels.get(k, f"set.{k}"), v) for k, v in spec.file_sets.items()}
        options |= {k: (f"{spec.labels[k]}: value {v!r}", v) for k, v in combo.items()}
        if spec.duration_s is not None:
            options["duration_s"] = (f"--duration {spec.duration_s}", spec.duration_s)
        if spec.controllers is not None:
            options["controllers"] = (spec.labels.get("controllers", f"--controller {','.join(spec.controllers)}"),
                                      spec.controllers)
        lp = load_profile(spec.profile, spec.sets, options)
        if lp.profile.plant.kind != "sim":
            raise ProfileError(f"{lp.source}: plant.kind = {lp.profile.plant.kind!r}: sweeps run simulated "
                               "profiles only (many runs at once, never on an arm)")
        resolved_combos.append(lp)
    lp = resolved_combos[0]
    seeds = spec.seeds if spec.seeds is not None else [lp.profile.seed]
    controllers = list(lp.profile.controllers)  # the same for every combination: controllers is not swept
    _refuse_if_large(len(resolved_combos) * len(controllers) * len(seeds), max_points, spec)
    # Points in the order a table reads best: strategy, then each axis, then seed.
    for controller in controllers:
        for lp in resolved_combos:
            resolved = lp.profile.model_copy(deep=True)
            resolved.controllers = [controller]
            if resolved.robot.urdf not in BUILTIN_MODELS:  # so that points/ID.yaml runs from anywhere
                resolved.robot.urdf = str((lp.source.parent / resolved.robot.urdf).resolve())
            point_lp = LoadedProfile(profile=resolved, source=lp.source, overridden=lp.overridden)
            exp = Experiment(point_lp, controller)  # the checks that need the robot (per-joint lengths, …)
            joints = list(exp.robot.joint_names)
            for seed in seeds:
                resolved.seed = seed
                data = resolved.model_dump(mode="json")
                pid = point_id(data)
                point = Point(len(points), pid, controller, seed, {k: _dotted(data, k) for k in params}, data,
                              str(lp.source.resolve()), dict(lp.overridden))
                if pid in seen:
                    raise ProfileError(f"two points of the sweep are the same run: {_describe(seen[pid])} "
                                       f"and {_describe(point)}")
                seen[pid] = point
                points.append(point)
    sweep_id = hashlib.sha256(",".join(sorted(seen)).encode()).hexdigest()[:8]
    return Sweep(spec, points, params, controllers, list(seeds), joints, lp.source, sweep_id, Path(lp.profile.log.dir))


def _describe(p: Point) -> str:
    return " ".join([p.controller, f"seed {p.seed}", *(f"{k}={v}" for k, v in p.params.items())])


# --- the table ------------------------------------------------------------------------------------


def metric_columns(n_joints: int) -> list[str]:
    return [f"{m}.j{j + 1}" for m in (*METRICS, *OBSERVER_METRICS) for j in range(n_joints)]


def columns(sweep_params: list[str], n_joints: int) -> list[str]:
    return ["point", "controller", "observer", "seed", *sweep_params, "outcome", "cycles", "simulated_s",
            *metric_columns(n_joints)]


def cell(value: Any) -> str:
    """A table cell: numbers exact (repr), strings as they are, lists and mappings as JSON."""
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return value
    return json.dumps(value, separators=(",", ":"))


@dataclass
class PointResult:
    id: str
    observer: str
    outcome: str  # "completed", or why the run stopped (a safety fault)
    fault: bool
    interrupted: bool
    cycles: int
    simulated_s: float
    metrics: dict[str, list[float]]  # METRICS and OBSERVER_METRICS, one value per joint
    wall_s: float
    cpu_s: float  # the worker's CPU time for the point: against wall_s, how much the machine was shared
    worker: str

    def row(self, point: Point, n_joints: int) -> list[str]:
        values = [point.id, point.controller, self.observer, str(point.seed), *(cell(v) for v in point.params.values()),
                  self.outcome, str(self.cycles), repr(self.simulated_s)]
        for m in (*METRICS, *OBSERVER_METRICS):
            values += [repr(float(x)) for x in self.metrics.get(m, [math.nan] * n_joints)]
        return values


# --- running one point ----------------------------------------------------------------------------


class MemoryLog:
    """RunLog's interface, keeping the cycles in memory; data() is the LogData that read_log would give
    for the file RunLog writes (same arrays, same layout), so report.analyse gives the same numbers."""

    def __init__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str],
                 lossless: bool = False, extra_topics: tuple[str, ...] = ()):
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise TypeError("run log metadata must map str to str")
        self.path, self.n_joints = Path(path), int(n_joints)
        self.fields: tuple[str, ...] = CYCLE_FIELDS + (TRUTH_FIELDS if with_truth else ())
        self.metadata = dict(metadata)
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
        if self._n == len(self._k):
            grow = len(self._k)
            self._k = np.concatenate([self._k, np.zeros(grow, np.int64)])
            self._t = np.concatenate([self._t, np.zeros(grow)])
            self._rows = np.concatenate([self._rows, np.zeros((grow, *self._rows.shape[1:]))])
        self._k[self._n], self._t[self._n], self._rows[self._n] = k, t, values
        self._n += 1

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {kind!r}")
        self.events.append({"t": float(t), "kind": kind, "reason": str(reason), "detail": str(detail)})

    def record(self, topic: str, t: float, payload: dict) -> None:
        if topic == TIMING_TOPIC:
            self.timing.append(payload)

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


@dataclass(frozen=True)
class Task:
    point: Point
    log_path: str | None  # None: metrics only, from the cycles in memory


# A local worker stops when the sweep is interrupted: its point ends like a run on Ctrl-C (the log
# closed with the reason) and whatever it is handed next returns at once. SIGINT goes to the whole
# process group on Ctrl-C; the workers ignore it and leave the decision to the sweep's own process.
_worker = {"stopping": False, "running": False}


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_stop)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="sweep-parent", daemon=True).start()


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
    from hilctl.log import read_log
    from hilctl.report import analyse

    point, where = task.point, f"{socket.gethostname()}:{os.getpid()}"
    if _worker["stopping"]:
        return PointResult(point.id, "", "interrupted", True, True, 0, 0.0, {}, 0.0, 0.0, where)
    started, cpu = time.perf_counter(), time.process_time()
    lp = LoadedProfile(profile=Profile.model_validate(point.profile), source=Path(point.source),
                       overridden=point.labels)
    exp = Experiment(lp, point.controller)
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
    return PointResult(point.id, exp.observer_kind, "completed" if not out.fault else out.reason, out.fault,
                       out.interrupted, out.cycles, result.simulated_s, metrics, time.perf_counter() - started,
                       time.process_time() - cpu, where)


# --- the folder -----------------------------------------------------------------------------------


@dataclass
class Folder:
    path: Path
    finished: dict[str, list[str]]  # point id → its row, from an earlier (interrupted) run of the sweep
    header: list[str]
    lock: Any = None  # the open lock file: the folder is this process's until it exits or closes it


LOCK = ".lock"


def lock_folder(path: Path):
    """An exclusive lock on the sweep's folder, held as long as the returned file stays open (the kernel
    drops it when the process ends, however it ends). A second sweep on the folder would run the same
    points again and rewrite the logs the first is writing: it is refused instead."""
    import fcntl

    try:
        fd = os.open(path / LOCK, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise HilctlError(f"cannot lock the sweep folder {path}: {exc.strerror}") from None
    lock = os.fdopen(fd, "r+")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = lock.read(100).strip()
        lock.close()
        raise HilctlError(f"{path}: another sweep is running in this folder" + (f" ({holder})" if holder else "")
                          + "; wait for it to finish, or choose another --out") from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"process {os.getpid()} on {socket.gethostname()}\n")
    lock.flush()
    return lock


def _manifest(sweep: Sweep, no_logs: bool) -> dict:
    spec = sweep.spec
    return {
        "sweep": sweep.id,
        "hilctl_version": hilctl.__version__,
        "profile": spec.profile,
        "profile_source": str(sweep.source),
        "controllers": sweep.controllers,
        "seeds": sweep.seeds,
        "duration_s": spec.duration_s,
        "set": [*(f"{k}={cell(v)}" for k, v in spec.file_sets.items()), *spec.sets],
        "grid": spec.grid,
        "random": {"samples": spec.samples, "seed": spec.sample_seed,
                   "params": {k: d.text() for k, d in spec.random.items()}} if spec.random else None,
        "params": sweep.params,
        "joints": sweep.joints,
        "points": len(sweep.points),
        "logs": not no_logs,
        "metrics": "report.analyse with each point's transient_s and a band of 1 mrad",
    }


def read_manifest(folder: Path) -> dict:
    try:
        data = read_yaml_mapping(folder / MANIFEST, "a sweep manifest")
    except ProfileError as exc:
        raise HilctlError(f"{folder}: not a readable sweep folder ({exc})") from None
    if not isinstance(data, dict) or not {"sweep", "params", "joints", "controllers"} <= set(data):
        raise HilctlError(f"{folder / MANIFEST}: not a hilctl sweep manifest")
    lists = {"params": str, "joints": str, "controllers": str, "seeds": int}
    for key, kind in lists.items():
        value = data.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, kind) and not isinstance(v, bool) for v in value):
            raise HilctlError(f"{folder / MANIFEST}: {key} is not a list of {kind.__name__}s: not a hilctl sweep "
                              "manifest, or a damaged one")
    if not data["joints"] or not isinstance(data["sweep"], (str, int)):
        raise HilctlError(f"{folder / MANIFEST}: damaged (no joints, or no sweep id)")
    return data


def read_rows(path: Path, header: list[str]) -> list[list[str]]:
    """The complete rows of a results table; a line cut short by a kill is dropped."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise HilctlError(f"cannot read {path}: {exc.strerror}") from None
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.reader(text.splitlines()))
    if not rows:
        return []
    if rows[0] != header:
        raise HilctlError(f"{path}: its columns are not this sweep's ({len(rows[0])} columns, expected {len(header)}: "
                          f"{', '.join(header[:5])}, …); move it away to start the table afresh")
    return [r for r in rows[1:] if len(r) == len(header)]


def _write_table(path: Path, header: list[str], rows: Iterable[list[str]]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)
    os.replace(tmp, path)


def open_folder(sweep: Sweep, path: Path | None, no_logs: bool) -> Folder:
    """Create the sweep's folder, or reopen it to resume: it must hold this sweep and no other."""
    path = sweep.default_folder if path is None else path
    header = columns(sweep.params, len(sweep.joints))
    if (path / MANIFEST).exists():
        other = read_manifest(path)
        if other["sweep"] != sweep.id:
            raise HilctlError(f"{path} holds another sweep ({other['sweep']}, {other.get('points')} points); "
                              f"this one is {sweep.id}: choose another --out")
    elif path.exists() and any(p.name != LOCK for p in path.iterdir()):
        raise HilctlError(f"{path} exists and is not a sweep folder: choose another --out")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise HilctlError(f"cannot write the sweep folder {path}: {exc.strerror}") from None
    lock = lock_folder(path)
    try:
        return _open_locked(sweep, path, no_logs, header, lock)
    except BaseException:
        lock.close()
        raise


def _open_locked(sweep: Sweep, path: Path, no_logs: bool, header: list[str], lock) -> Folder:
    if (path / MANIFEST).exists():  # again, under the lock: a sweep that started meanwhile wrote its own
        other = read_manifest(path)
        if other["sweep"] != sweep.id:
            raise HilctlError(f"{path} holds another sweep ({other['sweep']}, {other.get('points')} points); "
                              f"this one is {sweep.id}: choose another --out")
    try:
        (path / POINTS).mkdir(parents=True, exist_ok=True)
        manifest = _manifest(sweep, no_logs)
        (path / MANIFEST).write_text(f"# hilctl sweep: {len(sweep.points)} points; results in {TABLE}\n"
                                     + yaml.safe_dump(manifest, sort_keys=False, allow_unicode=True), "utf-8")
        for p in sweep.points:
            target = path / POINTS / f"{p.id}.yaml"
            if not target.exists():
                what = [p.controller, f"seed {p.seed}", *(f"{k}={cell(v)}" for k, v in p.params.items())]
                head = f"# sweep {sweep.id} point {p.id}: {', '.join(what)}"
                body = {**p.profile, "description": f"sweep {sweep.id} point {p.id}"}
                target.write_text(head + "\n" + yaml.safe_dump(body, sort_keys=False, allow_unicode=True), "utf-8")
        known = {p.id: p for p in sweep.points}
        finished = {r[0]: r for r in read_rows(path / TABLE, header) if r[0] in known}
        if not no_logs:  # a point finished without a log is run again when logs are asked for
            finished = {i: r for i, r in finished.items() if (path / LOGS / f"{i}.mcap").is_file()}
        # Start from the complete rows only: a torn last line must not be appended to.
        _write_table(path / TABLE, header, sorted(finished.values(), key=lambda r: known[r[0]].index))
    except OSError as exc:
        raise HilctlError(f"cannot write the sweep folder {path}: {exc.strerror}") from None
    return Folder(path, finished, header, lock)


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
              on_result: Callable[[Point, PointResult], None] | None = None) -> Outcome:
    """Run the points not yet finished; each finished point's row is written as it comes back, so an
    interrupted sweep keeps them. Raises KeyboardInterrupt after stopping the workers."""
    todo = [p for p in sweep.points if p.id not in folder.finished]
    by_id = {p.id: p for p in sweep.points}
    outcome = Outcome()
    rows = dict(folder.finished)
    if not no_logs:
        (folder.path / LOGS).mkdir(exist_ok=True)
    tasks = [Task(p, None if no_logs else str((folder.path / LOGS / f"{p.id}.mcap").resolve())) for p in todo]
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
            row = result.row(point, len(sweep.joints))
            table_csv.writerow(row)
            table.flush()
            timing_csv.writerow([result.id, f"{result.wall_s:.3f}", f"{result.cpu_s:.3f}", repr(result.simulated_s),
                                 result.worker])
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
                    _run_local(tasks, workers or default_workers(), record)
        except KeyboardInterrupt:
            outcome.interrupted = True
            raise
        finally:
            outcome.wall_s = time.perf_counter() - started
    # Every point is done: the table in the sweep's own order, the same for the same sweep.
    if len(rows) == len(sweep.points):
        _write_table(folder.path / TABLE, folder.header, sorted(rows.values(), key=lambda r: by_id[r[0]].index))
    return outcome


def _run_local(tasks: list[Task], workers: int, record: Callable[[PointResult], None]) -> None:
    """Worker processes on this machine (spawned: a fresh interpreter each, nothing inherited)."""
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init)
    futures = [pool.submit(run_point, t) for t in tasks]
    try:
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
        client.close()
        if cluster is not None:
            cluster.close()


def spec_from(file: Path | None, profile: str | None, sets: list[str], grid: list[str], random: list[str],
              samples: int | None, sample_seed: int | None, seeds: str | None, controllers: list[str] | None,
              duration_s: float | None) -> SweepSpec:
    """The command line over the sweep file: its options replace the file's, --grid adds axes."""
    spec = read_sweep_file(file) if file is not None else SweepSpec()
    if profile is not None:
        spec.profile = profile
    spec.sets = [*spec.sets, *sets]
    for text in grid:
        key, values = parse_grid(text)
        spec.grid[key], spec.labels[key] = values, f"--grid {text}"
    for text in random:
        key, dist = parse_random(text)
        spec.random[key], spec.labels[key] = dist, f"--random {text}"
    if samples is not None:
        spec.samples = samples
    elif spec.random and not spec.samples:
        spec.samples = 10
    if sample_seed is not None:
        spec.sample_seed = sample_seed
    if seeds is not None:
        spec.seeds = parse_seeds(seeds, f"--seeds {seeds}")
    if controllers:
        unknown = [c for c in controllers if c not in PRESETS]
        if unknown:
            raise ProfileError(f"--controller {unknown[0]}: unknown strategy; known: {', '.join(PRESETS)}")
        spec.controllers = list(controllers)
        spec.labels["controllers"] = f"--controller {','.join(controllers)}"
    if duration_s is not None:
        spec.duration_s = duration_s
    return spec
