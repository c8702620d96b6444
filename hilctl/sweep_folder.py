"""The sweep's folder: its manifest, the results table (one row per finished point), each point's
profile and log, and the lock that keeps a second sweep out."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

import hilctl
from hilctl.errors import HilctlError, ProfileError
from hilctl.profile import YAML_DUMPER, read_yaml_mapping
from hilctl.report import METRICS, OBSERVER_METRICS
from hilctl.sweep_plan import Point, Sweep

MANIFEST, TABLE, TIMING, POINTS, LOGS = "sweep.yaml", "results.csv", "timing.csv", "points", "logs"


# --- the table ------------------------------------------------------------------------------------


def metric_columns(n_joints: int) -> list[str]:
    return [f"{m}.j{j + 1}" for m in (*METRICS, *OBSERVER_METRICS) for j in range(n_joints)]


def columns(sweep_params: list[str], n_joints: int, draws: list[str] = ()) -> list[str]:
    """draws: the model's values drawn per seed (hilctl.uncertainty), one column each."""
    return ["point", "controller", "observer", "seed", *sweep_params, *draws, "outcome", "cycles", "simulated_s",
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
    drawn: dict[str, float] = field(default_factory=dict)  # the model's values drawn for the point's seed

    def row(self, point: Point, n_joints: int, draws: list[str] = ()) -> list[str]:
        values = [point.id, point.controller, self.observer, str(point.seed), *(cell(v) for v in point.params.values()),
                  *(cell(self.drawn.get(name, "")) for name in draws), self.outcome, str(self.cycles),
                  repr(self.simulated_s)]
        for m in (*METRICS, *OBSERVER_METRICS):
            values += [repr(float(x)) for x in self.metrics.get(m, [math.nan] * n_joints)]
        return values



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
        "draws": sweep.draws,
        "replay_of": sweep.replay_of,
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
    lists = {"params": str, "draws": str, "joints": str, "controllers": str, "seeds": int}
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


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(text, "utf-8")
    os.replace(tmp, path)


def write_table(path: Path, header: list[str], rows: Iterable[list[str]]) -> None:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    _write_atomic(path, out.getvalue())


def _refuse_foreign(sweep: Sweep, path: Path, unfinished: tuple[str, ...]) -> None:
    """A folder must hold this sweep's manifest, or nothing but what a sweep creating it writes first."""
    if (path / MANIFEST).exists():
        other = read_manifest(path)
        if other["sweep"] != sweep.id:
            raise HilctlError(f"{path} holds another sweep ({other['sweep']}, {other.get('points')} points); "
                              f"this one is {sweep.id}: choose another --out")
    elif any(p.name not in unfinished for p in path.iterdir()):
        raise HilctlError(f"{path} exists and is not a sweep folder: choose another --out")


def open_folder(sweep: Sweep, path: Path | None, no_logs: bool) -> Folder:
    """Create the sweep's folder, or reopen it to resume: it must hold this sweep and no other."""
    path = sweep.default_folder if path is None else path
    header = columns(sweep.params, len(sweep.joints), sweep.draws)
    if (path / MANIFEST).exists() or (path.exists() and not (path / LOCK).exists()):
        # Judged before a lock file is made in it. A lock file without a manifest is a sweep folder
        # another sweep is creating (the lock then says whose), or one left half-created: judged under it.
        _refuse_foreign(sweep, path, ())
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
    # Again under the lock: a sweep that started meanwhile may have written its own manifest, and one that
    # was killed while creating the folder leaves only what a sweep writes first.
    _refuse_foreign(sweep, path, (LOCK, POINTS, Path(MANIFEST).with_suffix(".tmp").name))
    try:
        (path / POINTS).mkdir(parents=True, exist_ok=True)
        manifest = _manifest(sweep, no_logs)
        # Whole or not at all: a sweep started beside this one reads the manifest before it asks for the lock.
        _write_atomic(path / MANIFEST, f"# hilctl sweep: {len(sweep.points)} points; results in {TABLE}\n"
                      + yaml.dump(manifest, Dumper=YAML_DUMPER, sort_keys=False, allow_unicode=True))
        for p in sweep.points:
            target = path / POINTS / f"{p.id}.yaml"
            if not target.exists():
                what = [p.controller, f"seed {p.seed}", *(f"{k}={cell(v)}" for k, v in p.params.items())]
                head = f"# sweep {sweep.id} point {p.id}: {', '.join(what)}"
                body = {**p.profile, "description": f"sweep {sweep.id} point {p.id}"}
                text = yaml.dump(body, Dumper=YAML_DUMPER, sort_keys=False, allow_unicode=True)
                target.write_text(head + "\n" + text, "utf-8")
        known = {p.id: p for p in sweep.points}
        finished = {r[0]: r for r in read_rows(path / TABLE, header) if r[0] in known}
        if not no_logs:  # a point finished without a log is run again when logs are asked for
            finished = {i: r for i, r in finished.items() if (path / LOGS / f"{i}.mcap").is_file()}
        # Start from the complete rows only: a torn last line must not be appended to.
        write_table(path / TABLE, header, sorted(finished.values(), key=lambda r: known[r[0]].index))
    except OSError as exc:
        raise HilctlError(f"cannot write the sweep folder {path}: {exc.strerror}") from None
    return Folder(path, finished, header, lock)
