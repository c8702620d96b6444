"""A sweep's points: every combination of its axes, strategy and seed, each a resolved profile whose hash
is its identity (Point, Sweep, plan)."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.errors import ProfileError
from hilctl.model import BUILTIN_MODELS
from hilctl.plants import plant_kind
from hilctl.profile import (
    LoadedProfile,
    load_profile,
    parse_override,
)
from hilctl.sweep_spec import SweepSpec, check_key
from hilctl.uncertainty import drawn_names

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
    replay_of: str | None = None  # a replay sweep's point: the recorded run it replays (hilctl.replay_sweep)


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
    draws: list[str] = field(default_factory=list)  # the model's values drawn per seed: results.csv columns
    replay_of: dict[str, str] | None = None  # a replay sweep: the recording's path and sha256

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
# development machine (a 2 s, 1 kHz sim point with the EKF-ESO in ≈ 50 ms, its cycles in compiled
# stretches; the points of a first sweep that run before those are cached take ≈ 2.5 times as long).
POINT_S, CYCLE_S = 0.01, 2.5e-5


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
    draws: dict[str, None] = {}  # an ordered set
    for combo in _combinations(spec):
        options = {k: (spec.labels.get(k, f"set.{k}"), v) for k, v in spec.file_sets.items()}
        options |= {k: (f"{spec.labels[k]}: value {v!r}", v) for k, v in combo.items()}
        if spec.duration_s is not None:
            options["duration_s"] = (f"--duration {spec.duration_s}", spec.duration_s)
        if spec.controllers is not None:
            options["controllers"] = (spec.labels.get("controllers", f"--controller {','.join(spec.controllers)}"),
                                      spec.controllers)
        lp = load_profile(spec.profile, spec.sets, options)
        if plant_kind(lp).on_bus:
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
            # The checks that need the robot (per-joint lengths, …); it never runs: no compiled stretches.
            exp = Experiment(point_lp, controller, compiled_cycles=False)
            joints = list(exp.robot.joint_names)
            draws |= dict.fromkeys(drawn_names(resolved.plant.uncertainty, len(joints)))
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
    return Sweep(spec, points, params, controllers, list(seeds), joints, lp.source, sweep_id, Path(lp.profile.log.dir),
                 list(draws))


def _describe(p: Point) -> str:
    return " ".join([p.controller, f"seed {p.seed}", *(f"{k}={v}" for k, v in p.params.items())])


@dataclass(frozen=True)
class Task:
    """A point as handed to a worker: what to run, and where its log goes."""

    point: Point
    log_path: str | None  # None: metrics only, from the cycles in memory
    # Compiled stretches only once they are in this machine's cache (a helper compiles them meanwhile),
    # else the loop's Python; False: compiled where they are missing (a Dask worker on another machine).
    cached_stretches_only: bool = False
