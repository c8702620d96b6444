"""What a simulated cycle's arithmetic costs: each kernel the compiled stretches call, called from a
compiled loop (no crossing from Python), on the `sim` profile's state 2 s into an E-E-NFTSMC run.

    python bench/cycle_kernels.py [--calls 20000] [--repeat 5]

Prints the minimum over --repeat blocks of --calls calls, µs a call. The sum is the floor of a cycle in
hilctl/sim_cycles.py's stretches: the loop's cost above it is the stretches' own (rows, the log's
hand-over, the statistics) and the run's set-up.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from hilctl import controllers, observers, rigidbody
from hilctl.experiment import Experiment
from hilctl.plants import sim
from hilctl.profile import load_profile
from hilctl.sweep import MemoryLog


@numba.njit
def plant_step(calls, links, base, tau, work, terms, constants, noise, y, memo):
    """As in a run: the period's first stage finds the ground truth's evaluation of its instant in memo."""
    start = work.copy()
    for _ in range(calls):
        work[:] = start
        sim.rk4_periods(links, base, tau, 1, 2.0, work, terms, constants, noise, y, memo)


@numba.njit
def ground_truth(calls, true_links, true_base, nominal_links, nominal_base, work, terms, constants, truth, memo):
    """As in a run: a new instant each time (memo emptied), which the truth evaluates afresh."""
    for _ in range(calls):
        memo[2][0] = np.nan
        sim.sim_truth(true_links, true_base, nominal_links, nominal_base, 2.0, work, terms, constants, truth, memo)


@numba.njit
def ekf_update(calls, links, base, x, P, tau, y, Q, r, dt, Ft, FP, Pm, Kt, L):
    x0, P0 = x.copy(), P.copy()
    for _ in range(calls):
        x[:] = x0
        P[:] = P0
        observers.ekf_eso_update(links, base, x, P, tau, y, Q, r, dt, Ft, FP, Pm, Kt, L, 1)


@numba.njit
def state_copy(calls, x, P):
    """What ekf_update spends putting its state back before each call (subtracted)."""
    x0, P0 = x.copy(), P.copy()
    for _ in range(calls):
        x[:] = x0
        P[:] = P0


@numba.njit
def control_law(calls, links, base, rows, gains, out):
    for _ in range(calls):
        controllers.nftsmc_torque(links, base, rows[0], rows[1], rows[2], rows[3], rows[4], rows[5], gains, out)


@numba.njit
def inertia_times(calls, links, q, a, out):
    zero, no_gravity = np.zeros(q.size), np.zeros(6)
    for _ in range(calls):
        rigidbody.rnea(links, no_gravity, q, zero, a, out)


@numba.njit
def one_aba(calls, links, base, q, v, tau, out):
    for _ in range(calls):
        rigidbody.aba(links, base, q, v, tau, out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    exp = Experiment(load_profile("sim", ["duration_s=2"]), "e-e-nftsmc", compiled_cycles=False)
    exp.run(log_type=MemoryLog)
    obs, plant, law = exp.parts["observer"], exp.plant, exp.parts["controller"]
    tc, nc = plant._true_chain, plant._nominal_chain
    tau, y = plant.tau.copy(), plant._y.copy()
    memo = sim.stage_memo(6)
    sim.sim_truth(tc.links, tc.base_acc, nc.links, nc.base_acc, 2.0, plant._work, plant._terms, plant._constants,
                  np.zeros((3, 6)), memo)  # the instant plant_step starts from, as the truth leaves it

    def best(fn, *fn_args) -> float:
        fn(10, *fn_args)  # compiled now
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            fn(args.calls, *fn_args)
            times.append((time.perf_counter() - t0) / args.calls * 1e6)
        return min(times)

    rows = np.vstack([np.sin(np.arange(6.0)), np.cos(np.arange(6.0)), np.zeros(6), obs.q, obs.qd, obs.a])
    costs = {
        "plant step (RK4: 3 ABA and the first stage's torque passes, measurement)": best(
            plant_step, tc.links, tc.base_acc, tau, plant._work, plant._terms, plant._constants, np.zeros(6), y,
            memo),
        "ground truth (ABA + RNEA)": best(ground_truth, tc.links, tc.base_acc, nc.links, nc.base_acc, plant._work,
                                          plant._terms, plant._constants, np.zeros((3, 6)), memo),
        "EKF-ESO update": best(ekf_update, obs.chain.links, obs.chain.base_acc, obs.x, obs.P, tau, y, obs.Q, obs.r,
                               obs.dt, obs.Ft, *obs._work) - best(state_copy, obs.x, obs.P),
        "control law (NFTSMC + RNEA)": best(control_law, law.chain.links, law.chain.base_acc, rows, law._gains,
                                            np.zeros((4, 6))),
        "d_hat = M0·a_hat (RNEA)": best(inertia_times, nc.links, obs.q, obs.a, np.zeros(6)),
    }
    for name, us in costs.items():
        print(f"{name:72s} {us:6.2f} µs")
    print(f"{'sum':72s} {sum(costs.values()):6.2f} µs")
    print(f"{'(one ABA alone)':72s} {best(one_aba, tc.links, tc.base_acc, plant.q, plant.v, tau, np.zeros(6)):6.2f} µs")


if __name__ == "__main__":
    main()
