"""Profiles: YAML experiment descriptions validated into typed configuration.

Precedence: the defaults below < the profile's YAML < `--set key.path=value` and CLI options.
Unknown keys, wrong types and out-of-range values are a ProfileError naming file, key and value.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hilctl.controllers import PRESETS
from hilctl.errors import ProfileError

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
# Per-joint quantities: one number for every joint, or a list with one entry per joint.
PerJoint = float | list[float]
NonNegativePerJoint = NonNegativeFloat | list[NonNegativeFloat]
PositivePerJoint = PositiveFloat | list[PositiveFloat]
ControllerName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class RobotConfig(Section):
    urdf: str = Field("ur5", description="builtin model name (ur5) or a URDF path, relative to the profile")
    armature: NonNegativePerJoint = Field(0.0, description="reflected rotor inertia per joint (kg·m²)")


class Uncertainty(Section):
    mass_scale: PositiveFloat = 1.0
    inertia_scale: PositiveFloat = 1.0


class Friction(Section):
    viscous: NonNegativePerJoint = 0.0  # N·m·s/rad
    coulomb: NonNegativePerJoint = 0.0  # N·m
    coulomb_velocity: PositiveFloat = 0.05  # rad/s, width of the smoothed sign


class PlantConfig(Section):
    kind: Literal["sim", "can"] = "sim"  # can: the arm on the bus of `bus`, spoken to by `driver`
    substeps: Annotated[int, Field(ge=1, le=1000)] = 1
    uncertainty: Uncertainty = Uncertainty()
    friction: Friction = Friction()
    noise_std: NonNegativeFloat = 0.0  # rad, Gaussian position noise
    quantization: NonNegativeFloat = 0.0  # rad per encoder count, 0 = off
    q0: PerJoint = 0.0
    v0: PerJoint = 0.0


class BusConfig(Section):
    interface: str = "socketcan"  # any python-can interface: socketcan, virtual, pcan, slcan, …
    channel: str = "can0"
    bitrate: Annotated[int, Field(gt=0, le=8_000_000)] = 1_000_000
    max_load: Annotated[float, Field(gt=0, le=1)] = 0.8  # leave room for SDO, heartbeat, retransmissions
    reply_timeout_s: PositiveFloat | None = None  # None: half the control period
    host: str = "127.0.0.1"  # interface socketcand: the server's address (`hilctl emulate` serves here)
    port: Annotated[int, Field(ge=1, le=65535)] = 29536  # interface socketcand: its TCP port


class DriverConfig(Section):
    name: str = "mit"  # a driver of the entry-point group hilctl.drivers
    params: dict[str, Any] = {}  # the driver's own settings (IDs, ranges); the driver validates them


class RealtimeConfig(Section):
    priority: Annotated[int, Field(ge=0, le=99)] = 40  # SCHED_FIFO priority; 0 = don't ask
    cpu: Annotated[int, Field(ge=0)] | None = None  # pin the loop to this core
    gc_freeze: bool = True  # no garbage collection pauses inside the loop


class EmulatorFaults(Section):
    silent: dict[int, NonNegativeFloat] = {}  # joint (1-based) → stops replying from t (s)
    malformed: dict[int, NonNegativeFloat] = {}  # joint → its replies are one byte short from t
    wrong_id: dict[int, NonNegativeFloat] = {}  # joint → its replies come on arbitration ID + 1 from t
    motor_fault: dict[int, tuple[NonNegativeFloat, str]] = {}  # joint → [t, fault name]
    late_from_s: NonNegativeFloat | None = None  # replies arrive late_s late from this time on
    late_s: NonNegativeFloat = 0.0
    die_at_s: NonNegativeFloat | None = None  # the emulated arm stops answering altogether


class EmulatorConfig(Section):
    physics_rate_hz: Annotated[float, Field(gt=0, le=20_000)] = 1000.0
    watchdog_s: PositiveFloat = 0.1  # motors disable themselves when commands stop this long
    faults: EmulatorFaults = EmulatorFaults()


class DisturbanceConfig(Section):
    kind: Literal["none", "paper", "constant"] = "none"
    scale: float = 1.0
    values: PerJoint = 0.0  # N·m, for kind 'constant'


class TrajectoryConfig(Section):
    kind: Literal["sine"] = "sine"
    amplitude: PerJoint = 1.0  # rad
    omega: PerJoint = 1.0  # rad/s
    phase: PerJoint = 0.0  # rad
    offset: PerJoint = 0.0  # rad
    blend_s: NonNegativeFloat = 0.0  # start from the measured pose and blend into the reference
    relative: bool = False  # offset counts from the measured start pose (needs blend_s > 0)


class EsoConfig(Section):
    omega0: PositiveFloat = 8.0
    alpha1: Annotated[float, Field(gt=0, le=1)] = 0.5
    alpha2: Annotated[float, Field(gt=0, le=1)] = 0.25
    delta: PositiveFloat = 0.01


class KalmanConfig(Section):
    omega0: PositiveFloat = 40.0  # rad/s, approximate filter bandwidth (sets the jerk noise)
    measurement_std: PositiveFloat = 1e-4  # rad, the filter's R = σ²


class ObserverConfig(Section):
    kind: Literal["auto", "none", "eso", "ekf-eso", "kf-eso"] = "auto"
    eso: EsoConfig = EsoConfig()
    kalman: KalmanConfig = KalmanConfig()


class SurfaceConfig(Section):
    p1: PositiveFloat = 0.5
    r1: PositiveFloat = 1.8
    p2: PositiveFloat = 0.05
    r2: PositiveFloat = 1.4
    p3: PositiveFloat = 0.1

    @model_validator(mode="after")
    def _nonsingular(self):
        if not (self.r1 > self.r2 > 1.0 and self.r2 < 2.0):
            raise ValueError(f"needs r1 > r2 > 1 and r2 < 2 (got r1={self.r1}, r2={self.r2})")
        return self


class ReachingConfig(Section):
    epsilon: NonNegativeFloat = 1.0
    k: NonNegativeFloat = 10.0
    gain_rate: NonNegativeFloat = 5.0
    eta: Annotated[float, Field(gt=0, lt=1)] = 0.5
    boundary: PositiveFloat = 0.02


class CtcConfig(Section):
    kp: NonNegativePerJoint = 100.0  # 1/s²
    kd: NonNegativePerJoint = 20.0  # 1/s


class ControllerConfig(Section):
    surface: SurfaceConfig = SurfaceConfig()
    reaching: ReachingConfig = ReachingConfig()
    ctc: CtcConfig = CtcConfig()


class SafetyConfig(Section):
    torque_limit: PositivePerJoint | None = None  # N·m; None = the URDF's effort limits
    torque_rate_limit: PositiveFloat | None = None  # N·m/s; None = off
    position_margin: NonNegativeFloat = 0.05  # rad past a URDF limit before a fault
    velocity_margin: NonNegativeFloat = 0.5  # rad/s over a URDF limit before a fault
    max_tracking_error: PositiveFloat | None = None  # rad; None = not supervised
    max_stale_cycles: Annotated[int, Field(ge=1)] = 3  # cycles without a joint's reply before a fault
    max_consecutive_overruns: Annotated[int, Field(ge=1)] = 10  # missed deadlines in a row before a fault
    max_missed_periods: Annotated[int, Field(ge=1)] = 10  # periods lost between two cycles (a stall): a fault


class LogConfig(Section):
    dir: str = "logs"


class Profile(Section):
    description: str = ""
    rate_hz: Annotated[float, Field(gt=0, le=100_000)] = 1000.0
    duration_s: Annotated[float, Field(gt=0, le=86_400)] = 10.0
    seed: Annotated[int, Field(ge=0)] = 0
    controllers: Annotated[list[ControllerName], Field(min_length=1)] = ["e-e-nftsmc"]
    transient_s: NonNegativeFloat = 2.0  # errors after this time are the steady-state figures
    robot: RobotConfig = RobotConfig()
    plant: PlantConfig = PlantConfig()
    disturbance: DisturbanceConfig = DisturbanceConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    observer: ObserverConfig = ObserverConfig()
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()
    log: LogConfig = LogConfig()
    bus: BusConfig = BusConfig()
    driver: DriverConfig = DriverConfig()
    realtime: RealtimeConfig = RealtimeConfig()
    emulator: EmulatorConfig = EmulatorConfig()

    def observer_for(self, controller: str) -> str:
        return PRESETS[controller].observer if self.observer.kind == "auto" else self.observer.kind


class LoadedProfile(BaseModel):
    """A validated profile and where it came from (for error messages and relative paths)."""

    profile: Profile
    source: Path
    overridden: dict[str, str] = {}

    def where(self, key: str) -> str:
        """How to name `key` in an error: the --set or option that set it, else file and key."""
        return self.overridden.get(key, f"{self.source}: {key}")


def shipped_profiles() -> dict[str, Path]:
    try:
        folder = Path(str(resources.files("hilctl.profiles")))
    except ModuleNotFoundError:
        # Imported from a source checkout without installing: the profiles sit beside the package.
        folder = Path(__file__).resolve().parents[1] / "profiles"
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def find_profile(name_or_path: str) -> Path:
    """A path, else ./profiles/NAME.yaml, else a profile shipped with hilctl."""
    as_path = Path(name_or_path).expanduser()
    if as_path.suffix in (".yaml", ".yml") or as_path.is_file():
        if not as_path.is_file():
            raise ProfileError(f"profile file not found: {as_path}")
        return as_path
    local = Path("profiles") / f"{name_or_path}.yaml"
    if local.is_file():
        return local
    shipped = shipped_profiles()
    if name_or_path in shipped:
        return shipped[name_or_path]
    raise ProfileError(f"unknown profile {name_or_path!r}; known: {', '.join(sorted(shipped))}")


def read_yaml_mapping(path: Path, what: str = "a profile") -> dict[str, Any]:
    """A YAML file's top-level mapping ({} when empty); one-line errors with the file, line and column."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ProfileError(f"{where}: malformed YAML: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: {what} must be a mapping of keys, got {type(data).__name__}")
    return data


def _merge(base: dict[str, Any], top: dict[str, Any], section: type[BaseModel]) -> dict[str, Any]:
    """Sections merge key by key; values replace, mappings too (a driver's params are one value:
    a profile for another driver must not inherit the base driver's keys)."""
    out = dict(base)
    for key, value in top.items():
        field = section.model_fields.get(key)
        sub = field.annotation if field is not None else None
        if isinstance(sub, type) and issubclass(sub, Section) and isinstance(value, dict) \
                and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value, sub)
        else:
            out[key] = value
    return out


def _read_with_bases(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The profile's keys over those of the profile it `extends` (found like --profile, or next to it)."""
    data = read_yaml_mapping(path)
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ProfileError(f"{path}: extends = {base!r}: expected a profile name or path")
    sibling = path.parent / f"{base}.yaml"
    try:
        base_path = sibling if sibling.is_file() else find_profile(base)
    except ProfileError as exc:
        raise ProfileError(f"{path}: extends = {base!r}: {exc}") from None
    if base_path.resolve() in seen:
        raise ProfileError(f"{path}: extends = {base!r}: profiles extend each other in a loop")
    base_data = _read_with_bases(base_path, (*seen, path.resolve()))
    _validate(base_data, base_path, {})  # a base's own mistakes are reported against the base's file
    return _merge(base_data, data, Profile)


def _validate(data: dict[str, Any], path: Path, overridden: dict[str, str]) -> Profile:
    try:
        return Profile.model_validate(data)
    except ValidationError as exc:
        raise ProfileError(_describe(exc, path, overridden)) from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """'a.b=value' → (['a', 'b'], value parsed as YAML, so numbers, lists and null work)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ProfileError(f"--set {text!r}: expected KEY=VALUE, e.g. --set observer.kalman.omega0=30")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.strip().split("."), value


def _apply(data: dict[str, Any], keys: list[str], value: Any, label: str) -> None:
    node = data
    for i, key in enumerate(keys[:-1]):
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ProfileError(f"{label}: {'.'.join(keys[:i + 1])} is a value, not a section")
        node = child
    node[keys[-1]] = value


_UNION_TAGS = ("function-", "literal", "list[", "float", "int", "constrained-", "union[")


def _clean(loc: tuple) -> list[str]:
    return [str(p) for p in loc if not str(p).startswith(_UNION_TAGS)]


def _describe(exc: ValidationError, path: Path, overridden: dict[str, str]) -> str:
    """One line for the first problem: where (file and key, or the --set/option that caused it) and why."""
    errors = exc.errors()
    first = _clean(errors[0]["loc"])
    # A per-joint value is `number | list of numbers`, so pydantic reports a failure per branch; of
    # those on the first field, the deepest is the specific one (the bad element, not "not a number").
    err = max((e for e in errors if _clean(e["loc"])[:len(first)] == first), key=lambda e: len(e["loc"]))
    loc = _clean(err["loc"])
    key = ".".join(p for p in loc if not p.isdigit()) or "(top level)"
    index = next((p for p in loc if p.isdigit()), None)
    # A --set of a.b.c may surface as an error at a.b (a cross-field rule) or at a (an unknown section).
    culprit = next(((k, label) for k, label in overridden.items()
                    if k == key or k.startswith(key + ".") or key.startswith(k + ".")), None)
    if culprit is None:
        where = f"{path}: {key}" + (f"[{index}]" if index is not None else "")
    else:
        where = culprit[1] if culprit[0] == key else f"{culprit[1]} ({key})"
    more = len({tuple(p for p in _clean(e["loc"]) if not p.isdigit()) for e in errors}) - 1
    suffix = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
    if err["type"] == "extra_forbidden":
        return f"{where}: unknown key{suffix}"
    msg = err["msg"].removeprefix("Value error, ")
    value = err.get("input")
    if culprit is not None:
        shown = "" if index is None else f": [{index}] = {value!r}"
    else:
        shown = "" if isinstance(value, dict) else f" = {value!r}"
    return f"{where}{shown}: {msg}{suffix}"


def load_profile(
    name_or_path: str,
    overrides: list[str] = (),
    options: dict[str, tuple[str, Any]] | None = None,
) -> LoadedProfile:
    """Load, apply `--set` overrides, then CLI options ({dotted key: (flag as typed, value)}; a None
    value means not given)."""
    path = find_profile(name_or_path)
    data = _read_with_bases(path, ())
    overridden: dict[str, str] = {}
    for text in overrides:
        keys, value = parse_override(text)
        _apply(data, keys, value, f"--set {text}")
        overridden[".".join(keys)] = f"--set {text}"
    for key, (flag, value) in (options or {}).items():
        if value is not None:
            _apply(data, key.split("."), value, flag)
            overridden[key] = flag
    profile = _validate(data, path, overridden)
    return LoadedProfile(profile=profile, source=path, overridden=overridden)
