"""Command shaping and supervision: what reaches the actuators, and when to stop.

Shaping, in this order: finite check → per-joint torque limit, where at or past a position limit or
over the velocity limit only torque pushing back into range passes → torque-rate limit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hilctl.errors import SafetyFault
from hilctl.jit import kernel

if TYPE_CHECKING:
    from hilctl.seams import PlantHealth


class Shaper:
    """The shaping is `shape_torque`, compiled; every call returns a new array."""

    def __init__(self, tau_max, q_min, q_max, v_max, dt: float, rate_limit: float | None = None):
        self.tau_max = np.asarray(tau_max, float)
        self.q_min, self.q_max, self.v_max = (np.asarray(x, float) for x in (q_min, q_max, v_max))
        self.max_step = np.inf if rate_limit is None else rate_limit * dt
        self.prev = np.zeros_like(self.tau_max)

    def reset(self, tau: np.ndarray | None = None) -> None:
        self.prev[:] = 0.0 if tau is None else tau

    def shape(self, tau_raw: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        tau = np.empty_like(self.prev)
        bad = shape_torque(tau_raw, q, qd, self.tau_max, self.q_min, self.q_max, self.v_max, self.max_step,
                           self.prev, tau)
        if bad:
            joints = (np.flatnonzero(~np.isfinite(tau_raw)) + 1).tolist()
            raise SafetyFault(f"non-finite controller torque on joint(s) {joints}")
        return tau


@kernel
def shape_torque(tau_raw, q, qd, tau_max, q_min, q_max, v_max, max_step, prev, out):
    """Into `out` (and `prev`), the shaped torque; returns True, and changes nothing, if any τ is not finite.

    Per joint: clip to ±τ_max; at or past a position limit, or over the velocity limit, only torque
    pushing back into range passes; then the rate limit |τ − τ_prev| ≤ max_step, after which the push-back
    rule is applied again, since cutting toward zero is always allowed and must not be rate-limited outward.
    """
    for j in range(tau_raw.size):
        if not np.isfinite(tau_raw[j]):
            return True
    for j in range(tau_raw.size):
        down = q[j] >= q_max[j] or qd[j] > v_max[j]
        up = q[j] <= q_min[j] or qd[j] < -v_max[j]
        tau = _push_back(min(max(tau_raw[j], -tau_max[j]), tau_max[j]), down, up)
        tau = _push_back(min(max(tau, prev[j] - max_step), prev[j] + max_step), down, up)
        out[j] = tau
        prev[j] = tau
    return False


@kernel
def _push_back(tau, down, up):
    if down:
        tau = min(tau, 0.0)
    if up:
        tau = max(tau, 0.0)
    return tau


class Supervisor:
    """Faults when a joint is past its position limit by more than a margin, faster than its velocity
    limit plus a margin, or (if set) farther than max_tracking_error from the reference."""

    def __init__(self, q_min, q_max, v_max, position_margin: float, velocity_margin: float,
                 max_tracking_error: float | None, max_stale_cycles: int = 3,
                 max_consecutive_overruns: int = 10, max_missed_periods: int = 10):
        self.q_lo = np.asarray(q_min, float) - position_margin
        self.q_hi = np.asarray(q_max, float) + position_margin
        self.v_hi = np.asarray(v_max, float) + velocity_margin
        self.max_error = max_tracking_error
        self.max_stale_cycles = max_stale_cycles
        self.max_consecutive_overruns = max_consecutive_overruns
        self.max_missed_periods = max_missed_periods

    def check_gap(self, missed: int, lateness: float, dt: float) -> None:
        """A cycle that starts more than max_missed_periods periods after its deadline — periods skipped, or
        a wake-up that late (a stopped process, a frozen machine) — is a fault before anything is sent: the
        last command, the estimates and the reference are all stale."""
        gap = missed * dt + lateness
        if gap > self.max_missed_periods * dt:
            raise SafetyFault(f"the loop stalled: {gap * 1e3:.0f} ms ({gap / dt:.0f} periods) without a cycle")

    def check_plant(self, plant: PlantHealth) -> None:
        """Feedback health of a plant on a bus: a motor's fault flag, or a joint silent for too long."""
        faults = plant.faults
        if faults:
            j, text = min(faults.items())
            raise SafetyFault(f"joint {j + 1} reports a motor fault: {text}")
        stale = plant.stale_cycles
        if stale.size and stale.max() >= self.max_stale_cycles:
            j = int(np.argmax(stale))
            raise SafetyFault(f"no feedback from joint {j + 1} for {int(stale[j])} cycles")

    def check(self, q: np.ndarray, qd: np.ndarray, e: np.ndarray) -> None:
        max_error = np.inf if self.max_error is None else self.max_error
        if first_violation(q, qd, e, self.q_lo, self.q_hi, self.v_hi, max_error) < 0:
            return
        # Rare: find the words in plain NumPy. NaN compares false with every limit, so it goes first.
        for name, x in (("position", q), ("velocity", qd), ("tracking error", e)):
            if not np.all(np.isfinite(x)):
                j = int(np.flatnonzero(~np.isfinite(x))[0])
                raise SafetyFault(f"joint {j + 1} {name} is not finite ({x[j]})")
        if np.any((q < self.q_lo) | (q > self.q_hi)):
            j = int(np.flatnonzero((q < self.q_lo) | (q > self.q_hi))[0])
            raise SafetyFault(f"joint {j + 1} position {q[j]:.4f} rad outside its limits")
        if np.any(np.abs(qd) > self.v_hi):
            j = int(np.flatnonzero(np.abs(qd) > self.v_hi)[0])
            raise SafetyFault(f"joint {j + 1} velocity {qd[j]:.3f} rad/s over its limit")
        j = int(np.argmax(np.abs(e)))
        raise SafetyFault(f"joint {j + 1} tracking error {e[j]:.4f} rad over {self.max_error} rad")


@kernel
def first_violation(q, qd, e, q_lo, q_hi, v_hi, max_error):
    """The first joint that is not finite or past a limit, else −1."""
    for j in range(q.size):
        if not (np.isfinite(q[j]) and np.isfinite(qd[j]) and np.isfinite(e[j])):
            return j
        if q[j] < q_lo[j] or q[j] > q_hi[j] or abs(qd[j]) > v_hi[j] or abs(e[j]) > max_error:
            return j
    return -1
