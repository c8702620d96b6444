"""What a sweep varies: its grid, random samples and seeds, from a sweep file and the command line
(SweepSpec), each key checked against the profile's schema."""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from hilctl.errors import ProfileError
from hilctl.profile import (
    Profile,
    Section,
    load_yaml,
    read_yaml_mapping,
)
from hilctl.registry import CONTROLLERS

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
        unknown = [c for c in controllers if c not in CONTROLLERS]
        if unknown:
            raise ProfileError(f"--controller {unknown[0]}: unknown strategy; known: {', '.join(CONTROLLERS)}")
        spec.controllers = list(controllers)
        spec.labels["controllers"] = f"--controller {','.join(controllers)}"
    if duration_s is not None:
        spec.duration_s = duration_s
    return spec
