"""The CiA 402 driver's `driver.params`: validated into a Cia402Config."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hilctl_drivers.cia402.protocol import (
    I16_MAX,
)

from hilctl.driver import (
    DriverError,
    param_error,
    param_number,
    param_per_joint,
    params_mapping,
    watchdog_seconds,
)

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class Cia402Config:
    node_ids: tuple[int, ...]
    rated_torque_mNm: tuple[int, ...] | None  # None: read 0x6076 from each drive
    max_torque_permille: tuple[int, ...]
    counts_per_rad: tuple[float, ...]
    velocity_pdo: bool
    counts_per_rad_per_s: tuple[float, ...] | None
    direction: tuple[int, ...]
    offset: tuple[float, ...]
    step_timeout_s: float
    heartbeat_node_id: int = 127  # the host's node-ID for its heartbeat, which each drive's watchdog watches


KEYS = ("node_ids", "rated_torque_mNm", "max_torque_permille", "counts_per_rad", "velocity_pdo",
        "counts_per_rad_per_s", "direction", "offset", "step_timeout_s", "watchdog_s", "heartbeat_node_id")


_bad, _number, _per_joint = param_error, param_number, param_per_joint


def _integers(key: str, raw: Any, values: list[float], lo: int, hi: int, what: str) -> tuple[int, ...]:
    if any(v != int(v) or not lo <= v <= hi for v in values):
        raise _bad(key, raw, f"expected {what}: integers in {lo}..{hi}")
    return tuple(int(v) for v in values)


def parse_params(params: Mapping[str, Any] | None, n_joints: int) -> Cia402Config:
    """Validate the profile's driver.params; every error names the key and the bad value."""
    params = params_mapping(params, n_joints, "CiA 402")
    n = n_joints
    for key in params:  # a misspelt `direction` silently defaulting to +1 would reverse a joint
        if key not in KEYS:
            raise _bad(key, params[key], f"unknown key; known keys: {', '.join(KEYS)}")

    if "node_ids" not in params:
        raise DriverError(f"driver.params.node_ids: required (a list of {n} CANopen node-IDs, 1..127)")
    raw_ids = params["node_ids"]
    if not isinstance(raw_ids, (list, tuple)) or len(raw_ids) != n:
        raise _bad("node_ids", raw_ids, f"expected a list of {n} node-IDs, one per joint")
    if any(isinstance(i, bool) or not isinstance(i, int) or not 1 <= i <= 127 for i in raw_ids):
        raise _bad("node_ids", raw_ids, "expected integers in 1..127")
    node_ids = tuple(raw_ids)
    dup = sorted({i for i in node_ids if node_ids.count(i) > 1})
    if dup:
        raise _bad("node_ids", list(raw_ids), f"duplicate node-ID(s) {', '.join(map(str, dup))}")

    rated_values = _per_joint(params, "rated_torque_mNm", n)
    rated = None
    if rated_values is not None:
        rated = _integers("rated_torque_mNm", params["rated_torque_mNm"], rated_values, 1, 0xFFFFFFFF,
                          "the motor rated torque 0x6076 in mNm")
    max_permille = _integers("max_torque_permille", params.get("max_torque_permille"),
                             _per_joint(params, "max_torque_permille", n, 1000), 1, I16_MAX,
                             "‰ of the rated torque (0x6072)")

    cpr = _per_joint(params, "counts_per_rad", n)
    if cpr is None:  # no default: a wrong scale would feed the controller a wrong pose
        raise DriverError(f"driver.params.counts_per_rad: required (position increments per rad, one value or "
                          f"a list of {n})")
    if any(x <= 0 for x in cpr):
        raise _bad("counts_per_rad", params["counts_per_rad"], "expected values > 0")

    velocity_pdo = params.get("velocity_pdo", False)
    if not isinstance(velocity_pdo, bool):
        raise _bad("velocity_pdo", velocity_pdo, "expected true or false")
    cprs = _per_joint(params, "counts_per_rad_per_s", n)
    if cprs is not None and any(x <= 0 for x in cprs):
        raise _bad("counts_per_rad_per_s", params["counts_per_rad_per_s"], "expected values > 0")
    if velocity_pdo and cprs is None:
        raise DriverError(f"driver.params.counts_per_rad_per_s: required with velocity_pdo: true (0x606C units "
                          f"per rad/s, one value or a list of {n})")

    direction = _per_joint(params, "direction", n, 1.0)
    if any(d not in (1.0, -1.0) for d in direction):
        raise _bad("direction", params["direction"], "expected +1 or -1 per joint")
    offset = _per_joint(params, "offset", n, 0.0)
    step = _number("step_timeout_s", params.get("step_timeout_s", 0.5))
    if not 0 < step <= 60:
        raise _bad("step_timeout_s", params["step_timeout_s"], "expected seconds in (0, 60]")
    watchdog_seconds(params, None)  # a bad value is an error now, not at bring-up
    host = params.get("heartbeat_node_id", 127)
    if isinstance(host, bool) or not isinstance(host, int) or not 1 <= host <= 127 or host in node_ids:
        raise _bad("heartbeat_node_id", host, "expected the host's own node-ID for its heartbeat, 1..127, none of "
                                              "node_ids")
    return Cia402Config(node_ids, rated, max_permille, tuple(cpr), velocity_pdo,
                        None if cprs is None else tuple(cprs), tuple(int(d) for d in direction), tuple(offset), step,
                        host)
