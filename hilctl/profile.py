"""Profiles: YAML experiment descriptions validated into typed configuration.

Precedence: the defaults below < the profile's YAML < `--set key.path=value` and CLI options.
Unknown keys, wrong types and out-of-range values are a ProfileError naming file, key and value.
"""

from __future__ import annotations

import copy
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hilctl.errors import ProfileError
from hilctl.plants import PLANT_KINDS
from hilctl.registry import CONTROLLERS, OBSERVER_KINDS
from hilctl.safeio import check_name, read_regular

# Hard limits on what a profile may be: a profile is small, hand-written text, and anything far past
# these is a mistake or an attack (a 42 MB file, an alias bomb, nesting that overflows the parser's stack).
MAX_PROFILE_BYTES = 1_000_000
MAX_DEPTH = 32  # nested mappings and lists
MAX_NODES = 100_000  # YAML nodes once every alias is expanded
MAX_TEXT = 10_000  # characters in any one string value (a description), after expanding aliases
MAX_JOINTS = 15  # the cycle message's layout (hilctl.cycle_codec)

# What hilctl writes YAML with: libyaml's emitter where PyYAML has it (the same text as the pure-Python
# one, a few times faster: a sweep writes a profile a point).
YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

# Every float is finite (the config below) and bounded: a value past its bound (omega0 = 1e200, a
# disturbance of 1e308 N·m) overflows the maths before supervision can stop anything, or is a typo.
HUGE = 1e6
PositiveFloat = Annotated[float, Field(gt=0, le=HUGE)]
NonNegativeFloat = Annotated[float, Field(ge=0, le=HUGE)]
Seconds = Annotated[float, Field(ge=0, le=86_400)]
Signed = Annotated[float, Field(ge=-HUGE, le=HUGE)]
Angle = Annotated[float, Field(ge=-100, le=100)]  # rad: positions, amplitudes, offsets
AngularRate = Annotated[float, Field(ge=-1e4, le=1e4)]  # rad/s
Scale = Annotated[float, Field(gt=0, le=100)]
Bandwidth = Annotated[float, Field(gt=0, le=1e4)]  # rad/s; ω0⁶ must stay far from overflow
Std = Annotated[float, Field(ge=0, le=1)]  # rad
Text = Annotated[str, Field(max_length=MAX_TEXT)]
Name = Annotated[str, Field(max_length=255)]
PathText = Annotated[str, Field(max_length=4095)]
Count = Annotated[int, Field(ge=1, le=1_000_000)]


def per_joint(item):
    """One number for every joint, or a list with one entry per joint."""
    return item | Annotated[list[item], Field(max_length=MAX_JOINTS)]


PerJoint = per_joint(Signed)
NonNegativePerJoint = per_joint(NonNegativeFloat)
PositivePerJoint = per_joint(PositiveFloat)
ControllerName = Literal[tuple(CONTROLLERS)]  # type: ignore[valid-type]
PlantKindName = Literal[tuple(PLANT_KINDS)]  # type: ignore[valid-type]


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class RobotConfig(Section):
    urdf: PathText = Field("ur5", description="builtin model name (ur5) or a URDF path, relative to the profile")
    armature: NonNegativePerJoint = Field(0.0, description="reflected rotor inertia per joint (kg·m²)")
    # A nominal-model file (`hilctl identify` writes one), relative to the profile: the observer's and the
    # controller's model. The simulated arm stays the URDF's (with plant.uncertainty).
    nominal: PathText | None = None


class Draw(Section):
    """A value drawn anew for each seed (hilctl.uncertainty): uniform in [lo, hi], or normal with a mean and
    a standard deviation; per_link: each link (joint) draws its own, else one value for all."""

    uniform: tuple[Signed, Signed] | None = None
    normal: tuple[Signed, NonNegativeFloat] | None = None
    per_link: bool = False

    @model_validator(mode="after")
    def _one_law(self):
        if (self.uniform is None) == (self.normal is None):
            raise ValueError("give one of uniform: [lo, hi] or normal: [mean, std]")
        if self.uniform is not None and not self.uniform[0] <= self.uniform[1]:
            raise ValueError(f"uniform: [{self.uniform[0]:g}, {self.uniform[1]:g}] needs lo ≤ hi")
        return self

    def bounds(self) -> tuple[float, float]:
        """Where the draws fall: the uniform's interval, the normal's mean ± 5 std."""
        if self.uniform is not None:
            return self.uniform
        mean, std = self.normal
        return mean - 5 * std, mean + 5 * std


class Uncertainty(Section):
    """The true arm against the nominal model: numbers, or Draws (a Monte Carlo over the model, per seed)."""

    mass_scale: Scale | Draw = 1.0  # each link's mass
    inertia_scale: Scale | Draw = 1.0  # each link's rotational inertia about its centre of mass
    viscous_scale: NonNegativeFloat | Draw = 1.0  # plant.friction.viscous
    coulomb_scale: NonNegativeFloat | Draw = 1.0  # plant.friction.coulomb
    armature_scale: NonNegativeFloat | Draw = 1.0  # robot.armature, in the true arm only
    disturbance_phase: Annotated[float, Field(ge=-100, le=100)] | Draw = 0.0  # rad, added to the sine's argument

    @model_validator(mode="after")
    def _scales_stay_positive(self):
        for key in ("mass_scale", "inertia_scale", "viscous_scale", "coulomb_scale", "armature_scale"):
            value = getattr(self, key)
            if isinstance(value, Draw):
                lo, hi = value.bounds()
                low_ok = lo > 0 if key in ("mass_scale", "inertia_scale") else lo >= 0
                if not low_ok or hi > 100:
                    raise ValueError(f"{key}: draws may fall in [{lo:g}, {hi:g}]; a scale must stay in "
                                     f"{'(0' if key in ('mass_scale', 'inertia_scale') else '[0'}, 100]"
                                     " (a normal's mean ± 5 std included)")
        return self


class Friction(Section):
    viscous: NonNegativePerJoint = 0.0  # N·m·s/rad
    coulomb: NonNegativePerJoint = 0.0  # N·m
    coulomb_velocity: Annotated[float, Field(gt=0, le=1e3)] = 0.05  # rad/s, width of the smoothed sign


class PlantConfig(Section):
    kind: PlantKindName = "sim"  # can: the arm on the bus of `bus`, spoken to by `driver`
    substeps: Annotated[int, Field(ge=1, le=1000)] = 1
    uncertainty: Uncertainty = Uncertainty()
    friction: Friction = Friction()
    noise_std: Std = 0.0  # rad, Gaussian position noise
    quantization: Std = 0.0  # rad per encoder count, 0 = off
    q0: per_joint(Angle) = 0.0
    v0: per_joint(AngularRate) = 0.0


class BusConfig(Section):
    interface: Name = "socketcan"  # any python-can interface: socketcan, virtual, pcan, slcan, …
    channel: Name = "can0"
    bitrate: Annotated[int, Field(gt=0, le=8_000_000)] = 1_000_000
    max_load: Annotated[float, Field(gt=0, le=1)] = 0.8  # leave room for SDO, heartbeat, retransmissions
    reply_timeout_s: Annotated[float, Field(gt=0, le=10)] | None = None  # None: half the control period
    fd: bool = False  # CAN FD frames (ISO 11898-1:2015); the drivers' payloads stay the same
    data_bitrate: Annotated[int, Field(gt=0, le=16_000_000)] | None = None  # FD: the data phase's bit rate
    bitrate_switch: bool = True  # FD: the data phase at data_bitrate (BRS); false: all at bitrate
    host: str = "127.0.0.1"  # interface socketcand: the server's address (`hilctl emulate` serves here)
    port: Annotated[int, Field(ge=1, le=65535)] = 29536  # interface socketcand: its TCP port


class DriverConfig(Section):
    name: Name = "mit"  # a driver of the entry-point group hilctl.drivers
    params: dict[str, Any] = {}  # the driver's own settings (IDs, ranges); the driver validates them


class RealtimeConfig(Section):
    priority: Annotated[int, Field(ge=0, le=99)] = 40  # SCHED_FIFO priority; 0 = don't ask
    cpu: Annotated[int, Field(ge=0, le=4095)] | None = None  # pin the loop to this core
    gc_freeze: bool = True  # no garbage collection pauses inside the loop


class EmulatorFaults(Section):
    silent: dict[int, Seconds] = {}  # joint (1-based) → stops replying from t (s)
    malformed: dict[int, Seconds] = {}  # joint → its replies are one byte short from t
    wrong_id: dict[int, Seconds] = {}  # joint → its replies come on arbitration ID + 1 from t
    motor_fault: dict[int, tuple[Seconds, Name]] = {}  # joint → [t, fault name]
    late_from_s: Seconds | None = None  # replies arrive late_s late from this time on
    late_s: Annotated[float, Field(ge=0, le=10)] = 0.0
    die_at_s: Seconds | None = None  # the emulated arm stops answering altogether


class EmulatorConfig(Section):
    physics_rate_hz: Annotated[float, Field(gt=0, le=20_000)] = 1000.0
    # Whether the emulated motors are configured for CAN FD (they answer in FD frames) or classic CAN;
    # None: as the bus (bus.fd). Set it apart from bus.fd to rehearse a motor configured for the other.
    fd: bool | None = None
    # The emulated motors' own configuration as they leave the factory, by the `motors` record's field names
    # (one value, or one per joint), e.g. v_max: [8, 8, 8, 30, 30, 10] or ctrl_mode: 2; the driver checks
    # the names. Their watchdog starts off (timeout_s 0), as real motors ship: the host sets it.
    motor_config: dict[Name, per_joint(Signed)] = {}
    faults: EmulatorFaults = EmulatorFaults()


class DisturbanceConfig(Section):
    kind: Literal["none", "paper", "constant"] = "none"
    scale: Annotated[float, Field(ge=-1e3, le=1e3)] = 1.0
    values: PerJoint = 0.0  # N·m, for kind 'constant'


class TrajectoryConfig(Section):
    kind: Literal["sine"] = "sine"
    amplitude: per_joint(Angle) = 1.0  # rad
    omega: per_joint(AngularRate) = 1.0  # rad/s
    phase: per_joint(Annotated[float, Field(ge=-1e4, le=1e4)]) = 0.0  # rad
    offset: per_joint(Angle) = 0.0  # rad
    blend_s: Seconds = 0.0  # start from the measured pose and blend into the reference
    relative: bool = False  # offset counts from the measured start pose (needs blend_s > 0)


class EsoConfig(Section):
    omega0: Bandwidth = 8.0
    alpha1: Annotated[float, Field(gt=0, le=1)] = 0.5
    alpha2: Annotated[float, Field(gt=0, le=1)] = 0.25
    delta: Annotated[float, Field(gt=0, le=10)] = 0.01


class KalmanConfig(Section):
    omega0: Bandwidth = 40.0  # rad/s, approximate filter bandwidth (sets the jerk noise)
    measurement_std: Annotated[float, Field(gt=0, le=1)] = 1e-4  # rad, the filter's R = σ²


class ObserverConfig(Section):
    kind: Literal[("auto", *OBSERVER_KINDS)] = "auto"  # type: ignore[valid-type]
    eso: EsoConfig = EsoConfig()
    kalman: KalmanConfig = KalmanConfig()


class SurfaceConfig(Section):
    p1: PositiveFloat = 0.5
    r1: Annotated[float, Field(gt=0, le=10)] = 1.8
    p2: PositiveFloat = 0.05
    r2: Annotated[float, Field(gt=0, le=10)] = 1.4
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
    boundary: Annotated[float, Field(gt=0, le=1e3)] = 0.02


class CtcConfig(Section):
    kp: NonNegativePerJoint = 100.0  # 1/s²
    kd: NonNegativePerJoint = 20.0  # 1/s


class ControllerConfig(Section):
    surface: SurfaceConfig = SurfaceConfig()
    reaching: ReachingConfig = ReachingConfig()
    ctc: CtcConfig = CtcConfig()


class SafetyConfig(Section):
    torque_limit: PositivePerJoint | None = None  # N·m; None = the URDF's effort limits
    torque_rate_limit: Annotated[float, Field(gt=0, le=1e9)] | None = None  # N·m/s; None = off
    position_margin: Annotated[float, Field(ge=0, le=100)] = 0.05  # rad past a URDF limit before a fault
    velocity_margin: Annotated[float, Field(ge=0, le=1e4)] = 0.5  # rad/s over a URDF limit before a fault
    max_tracking_error: Annotated[float, Field(gt=0, le=100)] | None = None  # rad; None = not supervised
    max_stale_cycles: Count = 3  # cycles without a joint's reply before a fault
    max_consecutive_overruns: Count = 10  # missed deadlines in a row before a fault
    max_missed_periods: Count = 10  # periods lost before one cycle (a stall): a fault


class IdentifyConfig(Section):
    """`hilctl identify`: the excitation (a Fourier series per joint) and the estimate."""

    period_s: Annotated[float, Field(gt=0, le=3600)] = 10.0  # the series' fundamental period
    periods: Annotated[int, Field(ge=1, le=100)] = 2  # identification run: whole periods
    harmonics: Annotated[int, Field(ge=1, le=20)] = 5
    amplitude: Annotated[float, Field(gt=0, le=10)] = 1.0  # rad, largest displacement from the start pose
    speed: Annotated[float, Field(gt=0, le=1)] = 0.5  # largest |q̇| as a fraction of the velocity limit
    torque_margin: Annotated[float, Field(ge=0, lt=1)] = 0.5  # nominal |τ| ≤ (1 − margin)·torque limit
    filter_hz: Annotated[float, Field(gt=0, le=1e4)] | None = None  # None: 5 × the top harmonic
    # rad/s, sign(q̇) smoothed as tanh(q̇/this); None: the one of COULOMB_VELOCITIES that fits best
    coulomb_velocity: Annotated[float, Field(gt=0, le=10)] | None = None
    candidates: Annotated[int, Field(ge=1, le=10_000)] = 40  # random coefficient sets tried
    refinements: Annotated[int, Field(ge=0, le=10_000)] = 60  # local-search steps from the best


class LogConfig(Section):
    dir: PathText = "logs"


class Profile(Section):
    description: Text = ""
    rate_hz: Annotated[float, Field(gt=0, le=100_000)] = 1000.0
    duration_s: Annotated[float, Field(gt=0, le=86_400)] = 10.0
    seed: Annotated[int, Field(ge=0, le=2**63 - 1)] = 0
    controllers: Annotated[list[ControllerName], Field(min_length=1, max_length=16)] = ["e-e-nftsmc"]
    transient_s: Seconds = 2.0  # errors after this time are the steady-state figures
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
    identify: IdentifyConfig = IdentifyConfig()

    def observer_for(self, controller: str) -> str:
        return CONTROLLERS[controller].observer if self.observer.kind == "auto" else self.observer.kind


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
    why = check_name(name_or_path)
    if why is not None:
        raise ProfileError(f"profile {_short(name_or_path)}: {why}")
    as_path = Path(name_or_path).expanduser()
    if as_path.suffix in (".yaml", ".yml") or "/" in name_or_path or (as_path.exists() and not as_path.is_dir()):
        if as_path.is_dir():
            raise ProfileError(f"{as_path}: is a directory, not a profile file")
        if not as_path.exists():
            raise ProfileError(f"profile file not found: {as_path}")
        return as_path  # what else it is (a FIFO, a device) is said when it is read
    local = Path("profiles") / f"{name_or_path}.yaml"
    if local.exists() and not local.is_dir():
        return local
    shipped = shipped_profiles()
    if name_or_path in shipped:
        return shipped[name_or_path]
    raise ProfileError(f"unknown profile {_short(name_or_path)}; known: {', '.join(sorted(shipped))}")


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with hilctl's limits: nesting depth (its composer recurses, so a deep file
    is a RecursionError), duplicate keys (PyYAML keeps the last one silently)."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested deeper than {MAX_DEPTH} levels",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                    key = (key_node.tag, key_node.value)
                    if key in seen:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {_short(key_node.value)}", key_node.start_mark)
                    seen.add(key)
        return super().construct_mapping(node, deep)


def _expanded_size(node, memo: dict[int, tuple[int, int]]) -> tuple[int, int]:
    """(nodes, characters) of the node with every alias expanded; an alias is the same node object
    again, so the memo makes this linear in the text while the count is of the expansion."""
    got = memo.get(id(node))
    if got is not None:
        return got
    if isinstance(node, yaml.ScalarNode):
        size = (1, len(node.value))
    else:
        children = [c for pair in node.value for c in pair] if isinstance(node, yaml.MappingNode) else node.value
        counts = [_expanded_size(c, memo) for c in children]
        size = (1 + sum(c[0] for c in counts), sum(c[1] for c in counts))
    memo[id(node)] = size
    return size


def load_yaml(text: str, where: str) -> Any:
    """YAML text (a profile, a sweep file, a --set value) under hilctl's limits; one-line ProfileErrors
    naming `where`, with the line and column for a syntax error."""
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        nodes, chars = _expanded_size(node, {})
        if nodes > MAX_NODES:
            raise ProfileError(f"{where}: {nodes:,} YAML nodes once its aliases are expanded; the limit is "
                               f"{MAX_NODES:,}")
        if chars > MAX_PROFILE_BYTES:
            raise ProfileError(f"{where}: {chars:,} characters once its aliases are expanded; the limit is "
                               f"{MAX_PROFILE_BYTES:,}")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f"{where}:{mark.line + 1}:{mark.column + 1}" if mark else where
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ProfileError(f"{at}: malformed YAML: {_short(problem, 200, as_text=True)}") from None
    except RecursionError:  # a guard only: compose_node's depth limit comes first
        raise ProfileError(f"{where}: nested too deeply") from None
    finally:
        loader.dispose()


def read_yaml_mapping(path: Path, what: str = "a profile") -> dict[str, Any]:
    """A YAML file's top-level mapping ({} when empty); one-line errors with the file, line and column."""
    try:
        raw = read_regular(path, MAX_PROFILE_BYTES)
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProfileError(f"{path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start})") from None
    data = load_yaml(text, str(path))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: {what} must be a mapping of keys, got {type(data).__name__}")
    return data


def _short(value: Any, limit: int = 80, as_text: bool = False) -> str:
    """A value as shown in an error: its repr, cut to a line (a 50 MB value must not be echoed)."""
    text = value if as_text else repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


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
        raise ProfileError(f"--set {_short(text)}: expected KEY=VALUE, e.g. --set observer.kalman.omega0=30")
    keys = key.strip().split(".")
    if not all(part.strip() for part in keys):
        raise ProfileError(f"--set {_short(text)}: {_short(key.strip())} is not a dotted key (an empty part), "
                           "e.g. --set observer.kalman.omega0=30")
    try:
        value = load_yaml(raw, f"--set {_short(text)}") if raw.strip() else ""
    except ProfileError as exc:
        if "malformed YAML" not in str(exc):
            raise  # over a limit: not to be taken as a string either
        value = raw
    return [part.strip() for part in keys], value


def _apply(data: dict[str, Any], keys: list[str], value: Any, label: str) -> None:
    node = data
    for i, key in enumerate(keys[:-1]):
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ProfileError(f"{label}: {'.'.join(keys[:i + 1])} is a value, not a section")
        node = child
    node[keys[-1]] = value


_UNION_TAGS = ("function-", "literal", "list[", "float", "int", "constrained-", "union[", "Draw")


def _clean(loc: tuple) -> list[str]:
    return [str(p) for p in loc if not str(p).startswith(_UNION_TAGS)]


def _describe(exc: ValidationError, path: Path, overridden: dict[str, str]) -> str:
    """One line for the first problem: where (file and key, or the --set/option that caused it) and why."""
    errors = exc.errors()
    first = _clean(errors[0]["loc"])
    # A per-joint value is `number | list of numbers`, so pydantic reports a failure per branch; of
    # those on the first field, the deepest is the specific one (the bad element, not "not a number").
    # Of two branches as deep, a rule's own message (a Draw's bounds) says more than "not a number".
    err = max((e for e in errors if _clean(e["loc"])[:len(first)] == first),
              key=lambda e: (len(e["loc"]), e["type"] == "value_error"))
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
        shown = "" if index is None else f": [{index}] = {_short(value)}"
    else:
        shown = "" if isinstance(value, dict) else f" = {_short(value)}"
    return f"{where}{shown}: {msg}{suffix}"


def load_profile(
    name_or_path: str,
    overrides: list[str] = (),
    options: dict[str, tuple[str, Any]] | None = None,
) -> LoadedProfile:
    """Load, apply `--set` overrides, then CLI options ({dotted key: (flag as typed, value)}; a None
    value means not given)."""
    path = find_profile(name_or_path)
    return profile_from_data(_read_with_bases(path, ()), path, overrides, options)


def profile_from_data(data: dict[str, Any], path: Path, overrides: list[str] = (),
                      options: dict[str, tuple[str, Any]] | None = None) -> LoadedProfile:
    """A profile's mapping (read from `path`, or a log's record of it) under overrides, as load_profile."""
    data = copy.deepcopy(data)  # the overrides write into nested sections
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
