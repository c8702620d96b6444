"""The one place that runs a control cycle, for every plant and clock.

    y     = plant.exchange(τ_{k-1})       one I/O call per cycle (the initial read at k = 0)
    est   = observer.update(y, τ_{k-1})   q̂, q̂̇, â of step k
    ref   = trajectory.sample(t_k)
    τ_c   = controller.compute(ref, est)
    τ_k   = shaper.shape(τ_c, …)          after supervision
    log.write_cycle(…)                    a copy and a queue put; never blocks
    clock.wait_next()
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hilctl.errors import LogError, SafetyFault


@dataclass
class LoopParts:
    plant: object
    observer: object
    controller: object
    shaper: object
    supervisor: object
    trajectory: object
    clock: object
    log: object
    stats: object
    inertia_times: Callable[[np.ndarray, np.ndarray], np.ndarray]
    n_cycles: int


@dataclass
class LoopOutcome:
    cycles: int
    reason: str
    fault: bool
    interrupted: bool = False


def run_loop(parts: LoopParts, progress: Callable[[int], None] | None = None,
             progress_every: int = 100) -> LoopOutcome:
    plant, obs, ctrl, shaper, sup = parts.plant, parts.observer, parts.controller, parts.shaper, parts.supervisor
    traj, clock, log, stats = parts.trajectory, parts.clock, parts.log, parts.stats
    truth = getattr(plant, "has_truth", False)
    n = obs.q.shape[0]
    row = np.zeros((len(log.fields), n))
    tau = np.zeros(n)
    k, t, done = 0, 0.0, 0
    # Stays so only if something unexpected (a bug) escapes the loop; the log still says so.
    reason, fault, interrupted = "aborted by an internal error", True, False
    clock.start()
    y = plant.start()
    obs.reset(y)
    shaper.reset()
    log.event(0.0, "start", "run started", f"{parts.n_cycles} cycles")
    try:
        for k in range(parts.n_cycles):
            t = clock.now()
            if k:
                y = plant.exchange(tau)
                obs.update(y, tau)
            q_d, qd_d, qdd_d = traj.sample(t)
            tau_c, e, s = ctrl.compute(q_d, qd_d, qdd_d, obs.q, obs.qd, obs.a)
            sup.check(y, obs.qd, e)
            tau = shaper.shape(tau_c, y, obs.qd)
            row[0], row[1], row[2], row[3] = q_d, qd_d, qdd_d, y
            row[4], row[5], row[6], row[7] = obs.q, obs.qd, obs.a, parts.inertia_times(obs.q, obs.a)
            row[8], row[9], row[10], row[11] = e, s, tau_c, tau
            if truth:
                q_true, qd_true, d_true = plant.truth()
                row[12], row[13], row[14] = q_true, qd_true, d_true
                stats.add(t, q_d - q_true, tau)
            else:
                stats.add(t, e, tau)
            log.write_cycle(k, t, row)
            done = k + 1
            if log.failed is not None:
                raise LogError(f"log writer failed: {log.failed}")
            if progress is not None and k % progress_every == 0:
                progress(k)
            clock.wait_next()
        reason, fault = "completed", False
    except SafetyFault as exc:
        reason, fault = str(exc), True
        log.event(t, "fault", reason, f"cycle {k}")
    except KeyboardInterrupt as exc:
        reason, fault, interrupted = f"interrupted ({exc or 'Ctrl-C'})", True, True
    except LogError as exc:
        reason, fault = str(exc), True
    finally:
        plant.stop()
        log.event(t, "stop", reason, f"{done} cycles")
    if progress is not None:
        progress(done)
    return LoopOutcome(cycles=done, reason=reason, fault=fault, interrupted=interrupted)
