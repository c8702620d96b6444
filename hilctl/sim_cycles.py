"""A simulated run's cycles, a stretch of them in one compiled call: the parts' own kernels, in the loop's order.

hilctl.loop.run_loop stays the one place that runs a cycle. Where every part of a simulated run has a
compiled form (`CompiledCycles.of`), it hands stretches of cycles to `run_cycles`, and runs in Python any
cycle that faults. From Python a cycle is a dozen calls into compiled code and a row's assignments;
called from here, each kernel costs its arithmetic only (bench/README.md). The kernels are the ones the
parts call, in the same order on the same values, so the trajectories are the Python loop's to the last
bit (tests/test_sim.py holds the two together for every strategy).

A stretch stops before a cycle that supervision or shaping refuses: what that cycle changed (the arm's
state and time, the observer's estimate and covariance) is put back, and the loop runs it in Python,
where the fault is told in words and the cycle logged as every fault is.
"""

from __future__ import annotations

import numpy as np

from hilctl import controllers, observers, rigidbody, safety, stats, trajectory
from hilctl.clock import SimClock
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.jit import kernel
from hilctl.plants import sim

# How run_cycles is told which observer and which law a run has.
OBSERVERS = {observers.FiniteDifference: 0, observers.HanESO: 1, observers.KfEso: 2, observers.EkfEso: 3}
LAWS = {controllers.Nftsmc: 0, controllers.ComputedTorquePD: 1}
FIELDS = CYCLE_FIELDS + TRUTH_FIELDS  # a row's layout as run_cycles writes it
STRETCH = 250  # cycles a call at most (≈ 5 ms): the loop's progress, Ctrl-C and log checks come between calls


class CompiledCycles:
    """A simulated run's parts as the arrays `run_cycles` takes (views of the parts' own state, which it
    updates in place), and the Python state brought up to date after each stretch: the arm's time and
    noise, the statistics' counts, the clock."""

    def __init__(self, plant: sim.SimPlant, observer, controller, reference: trajectory.Sine,
                 shaper: safety.Shaper, supervisor: safety.Supervisor, run_stats: stats.RunStats, clock: SimClock):
        self.plant, self.stats, self.clock = plant, run_stats, clock
        n = observer.q.size
        self.rows = np.zeros((STRETCH, len(FIELDS), n))
        self.tau = np.zeros(n)  # the torque the last cycle applied
        dt = float(clock.dt)
        tc, nc = plant._true_chain, plant._nominal_chain
        observer_kind = OBSERVERS[type(observer)]
        chain = observer.chain if observer_kind else controller.chain  # FiniteDifference has no model
        if observer_kind == 3:
            matrices = (observer.P, observer.Q, observer.Ft, *observer._work)
        else:
            matrices = (np.zeros((1, 1)),) * 7
        beta = getattr(observer, "beta", (0.0, 0.0, 0.0))
        observer_params = np.array([getattr(observer, "r", 0.0), *beta, getattr(observer, "alpha1", 0.0),
                                    getattr(observer, "alpha2", 0.0), getattr(observer, "delta", 0.0)])
        law = LAWS[type(controller)]
        gains = controller._gains if law == 0 else np.concatenate([controller.kp, controller.kd])
        t, s, v = reference, shaper, supervisor
        self._args = (
            dt, tc.links, tc.base_acc, nc.links, nc.base_acc, plant.substeps, plant._work, plant._terms,
            plant._constants, plant._memo, float(plant.quantization), plant._y,
            observer_kind, chain.links, chain.base_acc, observer.x, *matrices, observer_params,
            getattr(observer, "gain", np.zeros(3)),
            law, controller.chain.links, controller.chain.base_acc, gains,
            np.vstack([t.amplitude, t.omega, t.phase, t.offset]),
            np.vstack([s.tau_max, s.q_min, s.q_max, s.v_max]), float(s.max_step), s.prev,
            np.vstack([v.q_lo, v.q_hi, v.v_hi]), np.inf if v.max_error is None else float(v.max_error),
            float(run_stats.transient_s), run_stats.sum_e2, run_stats.max_e, run_stats.sum_abs_e_after,
            run_stats.sum_tau2, run_stats.peak_tau,
        )
        # Compiled (or loaded from the cache) now, not in the run's first stretch: no cycle, nothing changed.
        run_cycles(0, 0, plant.t, plant._zero_noise[None, :], 0, False, self.rows, self.tau, *self._args)

    @classmethod
    def of(cls, plant, observer, controller, reference, shaper: safety.Shaper, supervisor: safety.Supervisor,
           run_stats, clock) -> CompiledCycles | None:
        """The compiled form of a loop's parts (hilctl.loop.LoopParts' fields), or None where one of them
        has none: a plant other than the compiled simulated arm, a model Pinocchio serves, friction in the
        nominal model, a reference other than a sine, a clock other than the simulation's stepped one."""
        if not (isinstance(plant, sim.SimPlant) and plant.compiled and type(clock) is SimClock):
            return None
        kind = OBSERVERS.get(type(observer))
        if kind is None or (kind and getattr(observer, "chain", None) is None):
            return None
        if type(controller) not in LAWS or controller.chain is None or controller.friction is not None:
            return None
        if type(reference) is not trajectory.Sine or type(run_stats) is not stats.RunStats:
            return None
        if type(shaper) is not safety.Shaper or type(supervisor) is not safety.Supervisor:
            return None
        return cls(plant, observer, controller, reference, shaper, supervisor, run_stats, clock)

    def run(self, k: int, stop: int) -> tuple[int, np.ndarray, bool]:
        """Cycles k … stop − 1, at most STRETCH of them and no further than the arm's noise drawn, or up to
        the first one that faults. Returns how many ran, their rows, and whether the next cycle faults;
        the clock is at the next cycle."""
        plant = self.plant
        noisy = plant.noise_std > 0
        if noisy and plant._noise_at == len(plant._noise):
            plant._next_noise()  # the next block, drawn as the Python path draws it; its first row is used below
            plant._noise_at -= 1
        noise, at = (plant._noise, plant._noise_at) if noisy else (plant._zero_noise[None, :], 0)
        stop = min(stop, k + STRETCH)
        if noisy:
            stop = min(stop, k + (k == 0) + len(noise) - at)  # cycle 0 only reads: it draws none
        ran, after, plant.t = run_cycles(k, stop, plant.t, noise, at, noisy, self.rows, self.tau, *self._args)
        if noisy:
            plant._noise_at += ran - (k == 0 and ran > 0)
        self.stats.count += ran
        self.stats.count_after += after
        self.clock.k = k + ran
        return ran, self.rows[:ran], k + ran < stop


@kernel
def run_cycles(k0, k1, t_plant, noise, noise_at, noisy, rows, tau,
               dt, true_links, true_base, nominal_links, nominal_base, substeps, work, terms, constants,
               memo, quantization, y,
               observer_kind, observer_links, observer_base, x, P, Q, Ft, FP, Pm, Kt, L, observer_params, gain,
               law, law_links, law_base, gains, sine, shaping, max_step, prev, limits, max_error,
               transient, sum_e2, max_e, sum_abs_e_after, sum_tau2, peak_tau):
    """Cycles k0 … k1 − 1 of hilctl.loop.run_loop for a simulated arm, each into its row of `rows`;
    returns (cycles run, how many of them after the transient, the arm's time). Stops before a cycle that
    supervision or shaping refuses, with everything it changed put back."""
    n = y.size
    ref = np.empty((3, n))
    out = np.empty((4, n))
    truth = np.empty((3, n))
    d_hat = np.empty(n)
    e = np.empty(n)
    zero = np.zeros(n)
    weightless = np.zeros(6)
    Xs = np.empty((n, 6, 6))  # the law's transforms at q̂, d̂'s too where the two models share their kinematics
    law_kinematics = rigidbody.same_kinematics(law_links, nominal_links)
    state = x.reshape((3, n))
    saved_work, saved_state, saved_P = np.empty_like(work), np.empty_like(state), np.empty_like(P)
    after = 0
    for k in range(k0, k1):
        t = k * dt
        row = rows[k - k0]
        t_before = t_plant
        observers.copy_into(saved_work, work)
        observers.copy_into(saved_state, state)
        if observer_kind == 3:
            observers.copy_into(saved_P, P)
        if k:
            # plant.exchange(τ): τ held over the period, the measurement at its end
            t_plant = sim.rk4_periods(true_links, true_base, tau, substeps, t_plant, work, terms, constants,
                                      noise[noise_at], y, memo)
            if noisy:
                noise_at += 1
            if quantization > 0:
                for j in range(n):
                    y[j] = np.rint(y[j] / quantization) * quantization
            # observer.update(y, τ held, 1)
            if observer_kind == 0:
                for j in range(n):
                    state[1, j] = (y[j] - state[0, j]) / dt
                    state[0, j] = y[j]
            elif observer_kind == 1:
                observers.han_eso_update(observer_links, observer_base, state, work[2], y, dt, observer_params[1],
                                         observer_params[2], observer_params[3], observer_params[4],
                                         observer_params[5], observer_params[6], 1)
            elif observer_kind == 2:
                observers.kf_eso_update(observer_links, observer_base, state, work[2], y, dt, gain, 1)
            else:
                observers.ekf_eso_update(observer_links, observer_base, x, P, work[2], y, Q, observer_params[0], dt,
                                         Ft, FP, Pm, Kt, L, 1)
        trajectory.sample_sine(t, sine[0], sine[1], sine[2], sine[3], ref)
        if law == 0:  # nftsmc_torque, with its transforms kept for d̂
            controllers.nftsmc_command(ref[0], ref[1], ref[2], state[0], state[1], state[2], gains, out)
        else:
            for j in range(n):
                out[0, j] = ref[0, j] - state[0, j]
                out[1, j] = 0.0
                out[2, j] = ref[2, j] + gains[j] * out[0, j] + gains[n + j] * (ref[1, j] - state[1, j]) - state[2, j]
        rigidbody.forward_kinematics(law_links, state[0], Xs)
        rigidbody.rnea_at(law_links, law_base, Xs, state[1], out[2], out[3])
        refused = safety.first_violation(y, state[1], out[0], limits[0], limits[1], limits[2], max_error) >= 0
        if not refused:
            refused = safety.shape_torque(out[3], y, state[1], shaping[0], shaping[1], shaping[2], shaping[3],
                                          max_step, prev, tau)
        if refused:  # put back; the loop runs this cycle itself
            observers.copy_into(work, saved_work)
            observers.copy_into(state, saved_state)
            if observer_kind == 3:
                observers.copy_into(P, saved_P)
            return k - k0, after, t_before
        sim.sim_truth(true_links, true_base, nominal_links, nominal_base, t_plant, work, terms, constants, truth,
                      memo)
        if not law_kinematics:
            rigidbody.forward_kinematics(nominal_links, state[0], Xs)
        rigidbody.rnea_at(nominal_links, weightless, Xs, zero, state[2], d_hat)  # inertia_times' M0·â
        for j in range(n):
            row[0, j], row[1, j], row[2, j], row[3, j] = ref[0, j], ref[1, j], ref[2, j], y[j]
            row[4, j], row[5, j], row[6, j], row[7, j] = state[0, j], state[1, j], state[2, j], d_hat[j]
            row[8, j], row[9, j], row[10, j], row[11, j] = out[0, j], out[1, j], out[3, j], tau[j]
            row[12, j], row[13, j], row[14, j] = truth[0, j], truth[1, j], truth[2, j]
            e[j] = ref[0, j] - truth[0, j]
        is_after = t >= transient
        after += is_after
        stats.accumulate(e, tau, is_after, sum_e2, max_e, sum_abs_e_after, sum_tau2, peak_tau)
    return k1 - k0, after, t_plant

