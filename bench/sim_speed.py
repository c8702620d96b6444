"""Speed of the simulated experiment and of one control cycle's compute (issue 5's targets 1, 2, 4, 5).

    python bench/sim_speed.py [--repeat 7]

Prints medians over --repeat runs of:
  * `hilctl --help` and `hilctl run --profile sim` as whole commands (interpreter start included);
  * the loop of `--profile sim` in-process per simulated cycle, everything included (plant, observer,
    controller, shaping, supervision, ground truth, statistics, logging), with the 18-state EKF-ESO
    (its cycles in compiled stretches, hilctl/sim_cycles.py, and all in the loop's Python) and with the
    KF-ESO, and the speed-up over real time;
  * the same with the log's write_cycle replaced by a no-op: the difference is what logging costs the
    control thread, the writer thread's share of the interpreter included; and the time of the
    write_cycle call itself (median, p99, max: it must never block);
  * the compute a hardware cycle needs (observer update, control law, supervision and shaping), per
    cycle over a replayed run of the sim profile: median and p99;
  * with --parts, where a simulated cycle's time goes: each call the loop makes, timed alone (min over
    --repeat blocks of 5000 calls, the plant's state put back before each block).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hilctl.experiment import Experiment
from hilctl.log import RunLog
from hilctl.log_reader import read_log
from hilctl.profile import load_profile

HILCTL = Path(sys.executable).with_name("hilctl")


def wall(cmd: list[str], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def loop_per_cycle(log_dir: str, repeat: int, *overrides: str, compiled: bool = True) -> float:
    """s per cycle of Experiment.run (median of `repeat`); compiled=False: every cycle in the loop's Python."""
    times = []
    for _ in range(repeat):
        exp = Experiment(load_profile("sim", [f"log.dir={log_dir}", *overrides]), "e-e-nftsmc",
                         compiled_cycles=compiled)
        t0 = time.perf_counter()
        result = exp.run()
        times.append((time.perf_counter() - t0) / result.outcome.cycles)
    return statistics.median(times)


def write_cycle_calls(log_dir: str) -> np.ndarray:
    """Durations of every write_cycle call of one run in the loop's Python (a hardware run's hand-off),
    timed on the control thread."""
    durations, original, perf = [], RunLog.write_cycle, time.perf_counter

    def timed(self, k, t, values):
        t0 = perf()
        original(self, k, t, values)
        durations.append(perf() - t0)

    RunLog.write_cycle = timed
    try:
        Experiment(load_profile("sim", [f"log.dir={log_dir}"]), "e-e-nftsmc", compiled_cycles=False).run()
    finally:
        RunLog.write_cycle = original
    return np.array(durations)


def compute_per_cycle(log_dir: str) -> np.ndarray:
    """Replays a logged sim run's measurements and applied torques through a fresh observer, controller,
    supervisor and shaper, in the loop's order, timing each cycle's compute."""
    lp = load_profile("sim", [f"log.dir={log_dir}"])
    log = read_log(Experiment(lp, "e-e-nftsmc").run().log_path)
    parts = Experiment(lp, "e-e-nftsmc").parts
    obs, ctrl, sup, shaper, traj = (parts[k] for k in ("observer", "controller", "supervisor", "shaper", "trajectory"))
    y_all, tau_all = log.fields["q_meas"], log.fields["tau_applied"]
    obs.reset(y_all[0])
    perf, durations = time.perf_counter, np.zeros(len(y_all) - 1)
    for k in range(1, len(y_all)):
        q_d, qd_d, qdd_d = traj.sample(log.t[k])
        y, tau_prev = y_all[k], tau_all[k - 1]
        t0 = perf()
        obs.update(y, tau_prev)
        tau_c, e, _ = ctrl.compute(q_d, qd_d, qdd_d, obs.q, obs.qd, obs.a)
        sup.check(y, obs.qd, e)
        shaper.shape(tau_c, y, obs.qd)
        durations[k - 1] = perf() - t0
    return durations


def parts_per_cycle(log_dir: str, repeat: int, calls: int = 5000) -> dict[str, float]:
    """µs per call of each part of a simulated E-E-NFTSMC cycle, each timed alone (min over `repeat` blocks
    of `calls` calls), on the state of a run 2 s in."""
    lp = load_profile("sim", [f"log.dir={log_dir}", "duration_s=2"])
    exp = Experiment(lp, "e-e-nftsmc")
    log = read_log(exp.run().log_path)
    exp = Experiment(lp, "e-e-nftsmc")
    plant, parts = exp.plant, exp.parts
    obs, ctrl, sup, shaper, traj, stats = (parts[k] for k in ("observer", "controller", "supervisor", "shaper",
                                                              "trajectory", "stats"))
    inertia_times = parts["inertia_times"]
    y0, tau = log.fields["q_meas"][-1], log.fields["tau_applied"][-1]
    plant.q[:], plant.v[:] = log.fields["q_true"][-1], log.fields["qd_true"][-1]
    saved = plant.q.copy(), plant.v.copy(), plant.t
    obs.reset(y0)
    obs.update(y0, tau)
    q_d, qd_d, qdd_d = traj.sample(1.9)
    tau_c, e, _ = ctrl.compute(q_d, qd_d, qdd_d, obs.q, obs.qd, obs.a)

    def restore():
        plant.q[:], plant.v[:] = saved[0], saved[1]
        plant.t = saved[2]
        obs.reset(y0)

    cases = {
        "plant step (RK4 + measurement)": lambda: plant.exchange(tau),
        "ground truth": plant.truth,
        "observer update": lambda: obs.update(y0, tau),
        "control law": lambda: ctrl.compute(q_d, qd_d, qdd_d, obs.q, obs.qd, obs.a),
        "d_hat = M0·a_hat": lambda: inertia_times(obs.q, obs.a),
        "reference": lambda: traj.sample(1.9),
        "supervision + shaping": lambda: (sup.check(y0, obs.qd, e), shaper.shape(tau_c, y0, obs.qd)),
        "statistics": lambda: stats.add(1.9, e, tau),
    }
    out = {}
    perf = time.perf_counter
    for name, fn in cases.items():
        best = float("inf")
        for _ in range(repeat):
            restore()
            t0 = perf()
            for _ in range(calls):
                fn()
            best = min(best, (perf() - t0) / calls)
        out[name] = best * 1e6
    restore()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--parts", action="store_true", help="only the time of each part of a cycle")
    args = parser.parse_args()
    us = 1e6
    if args.parts:
        with tempfile.TemporaryDirectory() as tmp:
            loop_per_cycle(tmp, 1, "duration_s=0.1")
            parts = parts_per_cycle(tmp, args.repeat)
        for name, t in parts.items():
            print(f"{name:32s} {t:6.2f} µs")
        print(f"{'sum of the parts':32s} {sum(parts.values()):6.2f} µs")
        return
    with tempfile.TemporaryDirectory() as tmp:
        loop_per_cycle(tmp, 1)  # compile (or load) the kernels once before timing anything
        help_s = wall([str(HILCTL), "--help"], args.repeat)
        run_s = wall([str(HILCTL), "run", "--profile", "sim", "--set", f"log.dir={tmp}"], args.repeat)
        print(f"whole commands (median of {args.repeat}):  hilctl --help {help_s:.2f} s   "
              f"hilctl run --profile sim {run_s:.2f} s")
        for label, overrides, compiled in (("EKF-ESO", (), True), ("EKF-ESO", (), False),
                                           ("KF-ESO", ("observer.kind=kf-eso",), True)):
            per_cycle = loop_per_cycle(tmp, args.repeat, *overrides, compiled=compiled)
            how = "compiled stretches" if compiled else "the loop's Python"
            print(f"loop, {label:8s} {how:18s} {per_cycle * us:6.1f} µs per simulated 1 ms cycle = "
                  f"{1e-3 / per_cycle:5.1f}× real time")
        with_log = loop_per_cycle(tmp, args.repeat)
        originals = RunLog.write_cycle, RunLog.write_cycles
        RunLog.write_cycle = lambda self, k, t, values: None
        RunLog.write_cycles = lambda self, k, t, values: None
        try:
            without_log = loop_per_cycle(tmp, args.repeat)
        finally:
            RunLog.write_cycle, RunLog.write_cycles = originals
        calls = write_cycle_calls(tmp)
        print(f"logging   {with_log * us:6.1f} µs per cycle with the log, {without_log * us:.1f} without: "
              f"{(with_log - without_log) * us:+.1f} µs;  write_cycle call p50 {np.median(calls) * us:.1f} µs "
              f"p99 {np.percentile(calls, 99) * us:.1f} µs max {calls.max() * us:.0f} µs")
        compute = compute_per_cycle(tmp)
        print(f"compute   observer + controller + supervision + shaping: p50 {np.median(compute) * us:.1f} µs  "
              f"p99 {np.percentile(compute, 99) * us:.1f} µs  max {compute.max() * us:.0f} µs "
              f"({compute.size} cycles)")


if __name__ == "__main__":
    main()
