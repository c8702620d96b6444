"""What the MIT and CiA 402 drivers share: their `driver.params` validated into a typed model, and the
standard-ID frame both put on the bus.

A driver's parameters are a `DriverParams` model. Each field's type carries its own check, and every
failure becomes one DriverError line naming the key and the value: `driver.params.KEY: WHY (got VALUE)`
(`hilctl.driver.param_error`). The shared field types are here: per-joint numbers (one value for every
joint or a list of n), lists of CAN IDs (one per joint, no duplicates), direction and offset, timeouts
and the motors' watchdog. A model's `motor_torques` is the last line of defence on the bus: no
non-finite torque reaches a motor.
"""

import math
from collections.abc import Callable, Mapping
from numbers import Real
from typing import Annotated, Any, ClassVar

import can
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, ValidationInfo
from pydantic_core import PydanticCustomError

from hilctl.driver import DriverError, finite_torques, param_error, params_mapping, watchdog_seconds


def frame(arbitration_id: int, data: bytes) -> can.Message:
    """A classic data frame on a standard (11-bit) ID."""
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data))


# ------------------------------------------------------------------------------------------- errors


def invalid(why: str, value: Any, key: str | None = None) -> PydanticCustomError:
    """A field's check failed: `why` and the value to show. A model-level check names its `key`."""
    ctx = {"why": why, "value": value} if key is None else {"why": why, "value": value, "key": key}
    return PydanticCustomError("driver_param", "{why}", ctx)


def required(key: str, hint: str) -> PydanticCustomError:
    """A key another key's value makes required (`hint` says what it holds)."""
    return PydanticCustomError("driver_param_required", "required {hint}", {"key": key, "hint": hint})


class DriverParams(BaseModel):
    """A driver's validated `driver.params`. Fields without a default are required; their description
    says what they hold (`{n}`: the number of joints) for the error naming them. Unknown keys are errors:
    a misspelt `direction` silently defaulting to +1 would reverse a joint."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    driver: ClassVar[str]  # as the driver is named in errors

    @classmethod
    def parse(cls, params: Mapping[str, Any] | None, n_joints: int):
        """Validate the profile's driver.params; a failure is one DriverError naming the key and value."""
        params = params_mapping(params, n_joints, cls.driver)
        try:
            return cls.model_validate(params, context={"n": n_joints})
        except ValidationError as exc:
            raise cls._one_line(exc, n_joints) from None

    @classmethod
    def unknown_key(cls) -> str:
        return f"unknown key; known keys: {', '.join(cls.model_fields)}"

    @classmethod
    def _one_line(cls, exc: ValidationError, n: int) -> DriverError:
        # A misspelt key first: it is also why a required key would be reported missing.
        error = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
        ctx = error.get("ctx") or {}
        key = ctx.get("key") or ".".join(map(str, error["loc"]))  # a model-level check names its key
        if error["type"] == "extra_forbidden":
            return param_error(key, error["input"], cls.unknown_key())
        if error["type"] == "missing":
            return DriverError(f"driver.params.{key}: required ({cls.model_fields[key].description.format(n=n)})")
        if error["type"] == "driver_param_required":
            return DriverError(f"driver.params.{key}: {error['msg']}")
        if error["type"] == "driver_param":
            return param_error(key, ctx["value"], ctx["why"])
        return param_error(key, error["input"], error["msg"])  # pydantic's own: every field type checks first

    def motor_torques(self, tau: Any) -> list[float]:
        """Joint torques (N·m) as each motor's, by the model's `direction`; a non-finite one is a
        SafetyFault: never put a guessed torque on the bus."""
        direction = self.direction  # every driver's model has one
        return (finite_torques(tau, len(direction)) * direction).tolist()

    def joint_position(self, j: int, motor: float) -> float:
        """q_joint = direction·q_motor + offset (rad)."""
        return self.direction[j] * motor + self.offset[j]

    def motor_position(self, j: int, joint: float) -> float:
        return self.direction[j] * (joint - self.offset[j])


# ----------------------------------------------------------------------------------------- checks


def number(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise invalid("expected a finite number", value)
    return float(value)


Check = tuple[Callable[[float], bool], str]  # what every value must satisfy, and the error's words


def per_joint(*checks: Check, cast: Callable[[float], Any] = float) -> BeforeValidator:
    """One number for every joint, or a list of n; each check applies to every value."""

    def validate(value: Any, info: ValidationInfo) -> tuple:
        n = info.context["n"]
        if isinstance(value, (list, tuple)):
            if len(value) != n:
                raise invalid(f"expected one value or a list of {n}, got {len(value)} values", value)
            values = [number(x) for x in value]
        else:
            values = [number(value)] * n
        for ok, why in checks:
            if not all(ok(x) for x in values):
                raise invalid(why, value)
        return tuple(cast(x) for x in values)

    return BeforeValidator(validate)


def positive() -> Check:
    return lambda x: x > 0, "expected values > 0"


def integers(lo: int, hi: int, what: str) -> Check:
    return lambda x: x == int(x) and lo <= x <= hi, f"expected {what}: integers in {lo}..{hi}"


def integer(lo: int, hi: int, why: str) -> BeforeValidator:
    """One integer in lo..hi (not a bool, not a float)."""

    def validate(value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise invalid(why, value)
        return value

    return BeforeValidator(validate)


def id_list(lo: int, hi: int, noun: str, hex_ids: bool) -> BeforeValidator:
    """A list of one ID per joint, each in lo..hi, no two alike; `noun` names one in errors."""
    show = (lambda i: f"0x{i:03X}") if hex_ids else str
    span = f"{lo}..0x{hi:X}" if hex_ids else f"{lo}..{hi}"

    def validate(value: Any, info: ValidationInfo) -> tuple[int, ...]:
        n = info.context["n"]
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise invalid(f"expected a list of {n} {noun}s, one per joint", value)
        if any(isinstance(i, bool) or not isinstance(i, int) or not lo <= i <= hi for i in value):
            raise invalid(f"expected integers in {span}", value)
        dup = sorted({i for i in value if value.count(i) > 1})
        if dup:
            raise invalid(f"duplicate {noun}(s) {', '.join(map(show, dup))}", list(value))
        return tuple(value)

    return BeforeValidator(validate)


def seconds(top: float) -> BeforeValidator:
    def validate(value: Any) -> float:
        x = number(value)
        if not 0 < x <= top:
            raise invalid(f"expected seconds in (0, {top:g}]", value)
        return x

    return BeforeValidator(validate)


def flag(value: Any) -> bool:
    if not isinstance(value, bool):
        raise invalid("expected true or false", value)
    return value


def _watchdog(value: Any) -> float:
    # hilctl.driver owns the watchdog's bounds (it also derives the default from the control period); its
    # DriverError is already the one line, and pydantic lets any error but a ValueError through unchanged.
    return watchdog_seconds({"watchdog_s": value}, None)


# The fields both drivers have. Per-joint defaults are validated too (validate_default), into n values.
Direction = Annotated[tuple[int, ...], per_joint((lambda d: d in (1.0, -1.0), "expected +1 or -1 per joint"),
                                                 cast=int)]
Offset = Annotated[tuple[float, ...], per_joint()]  # rad, added after direction
Watchdog = Annotated[float | None, BeforeValidator(_watchdog)]  # None: WATCHDOG_PERIODS control periods
Flag = Annotated[bool, BeforeValidator(flag)]


def default(value: Any) -> Any:
    """A per-joint field's default, one value for every joint."""
    return Field(value, validate_default=True)

