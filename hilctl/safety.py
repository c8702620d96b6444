"""Command shaping and supervision (DESIGN section 7): what reaches the actuators, and when to stop.

Shaping, in this order: finite check → per-joint torque limit, where at or past a position limit or
over the velocity limit only torque pushing back into range passes → torque-rate limit.
"""

from __future__ import annotations

import numpy as np

from hilctl.errors import SafetyFault


class Shaper:
    def __init__(self, tau_max, q_min, q_max, v_max, dt: float, rate_limit: float | None = None):
        self.tau_max = np.asarray(tau_max, float)
        self.q_min, self.q_max, self.v_max = (np.asarray(x, float) for x in (q_min, q_max, v_max))
        self.max_step = None if rate_limit is None else rate_limit * dt
        self.prev = np.zeros_like(self.tau_max)

    def reset(self, tau: np.ndarray | None = None) -> None:
        self.prev[:] = 0.0 if tau is None else tau

    def shape(self, tau_raw: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        if not np.all(np.isfinite(tau_raw)):
            bad = [int(i) + 1 for i in np.flatnonzero(~np.isfinite(tau_raw))]
            raise SafetyFault(f"non-finite controller torque on joint(s) {bad}")
        tau = np.clip(tau_raw, -self.tau_max, self.tau_max)
        push_down = (q >= self.q_max) | (qd > self.v_max)
        push_up = (q <= self.q_min) | (qd < -self.v_max)
        tau = np.where(push_down, np.minimum(tau, 0.0), tau)
        tau = np.where(push_up, np.maximum(tau, 0.0), tau)
        if self.max_step is not None:
            tau = np.clip(tau, self.prev - self.max_step, self.prev + self.max_step)
            # The rate limit must not keep pushing outward at a limit: cutting toward zero is always allowed.
            tau = np.where(push_down, np.minimum(tau, 0.0), tau)
            tau = np.where(push_up, np.maximum(tau, 0.0), tau)
        self.prev[:] = tau
        return tau


class Supervisor:
    """Faults when a joint is past its position limit by more than a margin, faster than its velocity
    limit plus a margin, or (if set) farther than max_tracking_error from the reference."""

    def __init__(self, q_min, q_max, v_max, position_margin: float, velocity_margin: float,
                 max_tracking_error: float | None, max_stale_cycles: int = 3,
                 max_consecutive_overruns: int = 10):
        self.q_lo = np.asarray(q_min, float) - position_margin
        self.q_hi = np.asarray(q_max, float) + position_margin
        self.v_hi = np.asarray(v_max, float) + velocity_margin
        self.max_error = max_tracking_error
        self.max_stale_cycles = max_stale_cycles
        self.max_consecutive_overruns = max_consecutive_overruns

    def check_plant(self, plant) -> None:
        """Feedback health of a plant on a bus: a motor's fault flag, or a joint silent for too long."""
        faults = getattr(plant, "faults", None)
        if faults:
            j, text = min(faults.items())
            raise SafetyFault(f"joint {j + 1} reports a motor fault: {text}")
        stale = getattr(plant, "stale_cycles", None)
        if stale is not None and stale.size and stale.max() >= self.max_stale_cycles:
            j = int(np.argmax(stale))
            raise SafetyFault(f"no feedback from joint {j + 1} for {int(stale[j])} cycles")

    def check(self, q: np.ndarray, qd: np.ndarray, e: np.ndarray) -> None:
        for name, x in (("position", q), ("velocity", qd), ("tracking error", e)):
            if not np.all(np.isfinite(x)):  # NaN compares false with every limit: catch it first
                j = int(np.flatnonzero(~np.isfinite(x))[0])
                raise SafetyFault(f"joint {j + 1} {name} is not finite ({x[j]})")
        if np.any((q < self.q_lo) | (q > self.q_hi)):
            j = int(np.flatnonzero((q < self.q_lo) | (q > self.q_hi))[0])
            raise SafetyFault(f"joint {j + 1} position {q[j]:.4f} rad outside its limits")
        if np.any(np.abs(qd) > self.v_hi):
            j = int(np.flatnonzero(np.abs(qd) > self.v_hi)[0])
            raise SafetyFault(f"joint {j + 1} velocity {qd[j]:.3f} rad/s over its limit")
        if self.max_error is not None and np.any(np.abs(e) > self.max_error):
            j = int(np.argmax(np.abs(e)))
            raise SafetyFault(f"joint {j + 1} tracking error {e[j]:.4f} rad over {self.max_error} rad")
