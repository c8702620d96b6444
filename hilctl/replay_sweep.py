"""`hilctl sweep --replay LOG`: tune an observer on one recording. Each point is a replay (hilctl.replay)
of the same log under one combination of the grid's (or the random samples') values, and optionally
another strategy evaluated open loop; its row holds report.analyse of the replayed cycles. The tracking
figures are the recording's own (nothing acted), so the sweep report ranks the points by estimation
error: against ground truth where the log has it (simulated and emulated arms), else against the
nominal model's inverse-dynamics residual.

A point's identity is its resolved profile and the recording's sha256: the same sweep of the same file
resumes, a sweep of another recording (or of the same name re-recorded) is another sweep.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from hilctl.errors import LogError, ProfileError
from hilctl.log_reader import LogData, read_log
from hilctl.model import BUILTIN_MODELS
from hilctl.profile import LoadedProfile, Profile
from hilctl.replay import check_pairable, replay_log, sha256, source_profile, write_replay
from hilctl.sweep_folder import PointResult
from hilctl.sweep_plan import Point, Sweep, Task, _combinations, _dotted, _refuse_if_large, point_id
from hilctl.sweep_spec import SweepSpec, check_key


def read_whole(source: Path) -> LogData:
    log = read_log(source)
    if log.warnings:
        raise LogError(f"{log.warnings[0]}: replay needs the whole run")
    check_pairable(log)
    return log


def plan_replay(spec: SweepSpec, source: Path, max_points: int) -> Sweep:
    """The points of a replay sweep, every one checked before anything runs."""
    if spec.seeds is not None:
        raise ProfileError("--seeds: a replay sweep has no seeds (the noise is the recording's)")
    if spec.duration_s is not None:
        raise ProfileError("--duration: a replay sweep replays the whole recording")
    if spec.random and spec.samples < 1:
        raise ProfileError(f"{spec.labels[next(iter(spec.random))]}: random parameters need --samples ≥ 1")
    log = read_whole(source)
    digest = sha256(source)
    spec.profile = str(source)  # what the manifest names as the sweep's profile: the recording's
    params = [*spec.grid, *spec.random]
    for key in params:
        check_key(key, spec.labels[key])
    controllers = spec.controllers or [log.metadata.get("controller") or source_profile(log).profile.controllers[0]]
    combos = _combinations(spec)
    _refuse_if_large(len(combos) * len(controllers), max_points, spec)
    points: list[Point] = []
    seen: set[str] = set()
    for controller in controllers:
        for combo in combos:
            options = {k: (spec.labels.get(k, f"set.{k}"), v) for k, v in spec.file_sets.items()}
            options |= {k: (f"{spec.labels[k]}: value {v!r}", v) for k, v in combo.items()}
            lp = source_profile(log, spec.sets, None, options)
            resolved = lp.profile.model_copy(deep=True)
            resolved.controllers = [controller]
            if resolved.robot.urdf not in BUILTIN_MODELS:  # so that the point runs from anywhere
                resolved.robot.urdf = str((lp.source.parent / resolved.robot.urdf).resolve())
            data = resolved.model_dump(mode="json")
            pid = point_id({**data, "replay_of_sha256": digest})
            if pid in seen:
                raise ProfileError(f"two points of the sweep are the same replay ({controller}, "
                                   + ", ".join(f"{k}={v}" for k, v in combo.items()) + ")")
            seen.add(pid)
            points.append(Point(len(points), pid, controller, resolved.seed, {k: _dotted(data, k) for k in params},
                                data, str(lp.source), dict(lp.overridden), str(source.resolve())))
    names = log.metadata.get("joint_names", "")
    n = log.fields["q_meas"].shape[1]
    joints = names.split(",") if names and len(names.split(",")) == n else [f"joint{j + 1}" for j in range(n)]
    sweep_id = hashlib.sha256(",".join(sorted(seen)).encode()).hexdigest()[:8]
    return Sweep(spec, points, params, controllers, [points[0].seed], joints, source, sweep_id, source.parent,
                 replay_of={"log": str(source.resolve()), "sha256": digest})


_logs: dict[str, LogData] = {}  # per worker process: the recording is read once, not once per point


def run_replay_point(task: Task, where: str) -> PointResult:
    from hilctl.report import analyse

    point = task.point
    started, cpu = time.perf_counter(), time.process_time()
    log = _logs.get(point.replay_of)
    if log is None:
        log = _logs[point.replay_of] = read_whole(Path(point.replay_of))
    lp = LoadedProfile(profile=Profile.model_validate(point.profile), source=Path(point.source),
                       overridden=point.labels)
    replayed = replay_log(log, controller=point.controller, lp=lp)
    replayed.metadata["replay_sets"] = json.dumps([f"{k}={v}" for k, v in point.params.items()])
    path = Path(task.log_path or f"{point.id}.mcap")
    if task.log_path is not None:
        path.unlink(missing_ok=True)  # left by an interrupted run of this point (the sweep holds the lock)
        write_replay(replayed, path)
    data = LogData(path, replayed.metadata, replayed.k, replayed.t, replayed.fields, replayed.events, True)
    report = analyse(data)
    metrics = {m: v.tolist() for m, v in report.metrics.items()}
    metrics |= {m: v.tolist() for m, v in (report.observer or {}).items()}
    t = replayed.t
    simulated = float(t[-1] - t[0]) + 1.0 / lp.profile.rate_hz
    return PointResult(point.id, replayed.metadata["observer"], "completed", False, False, len(t), simulated, metrics,
                       time.perf_counter() - started, time.process_time() - cpu, where or f"{os.getpid()}")
