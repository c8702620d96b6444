"""How fast `hilctl replay` re-runs a recording: a 10 s, 1 kHz EKF-ESO run of the sim profile.

    python bench/replay_speed.py [--duration S] [--repeat R]

Records the run once (hilctl run's Experiment), then times R times each: the replay's compute alone
(the observer pass and the controller's open-loop pass, hilctl.replay.replay_log without reading),
read + replay + write (hilctl.replay.replay), and the whole `hilctl replay` command (interpreter start
and kernel loading included); beside them, one EKF-ESO update split into its two parts. Prints medians
as multiples of real time (run seconds per wall second). The machine is shared and noisy: trust the
medians and the ratios within one run, not single figures.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from timing import timed

from hilctl.builders import load_robot, make_observer
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.observers import ekf_step
from hilctl.profile import load_profile
from hilctl.replay import replay, replay_log


def show(name: str, times: list[float], run_s: float) -> None:
    med = statistics.median(times)
    print(f"{name:34s} median {med * 1e3:8.1f} ms = {run_s / med:6.1f}× real time   "
          f"(min {min(times) * 1e3:.1f}, max {max(times) * 1e3:.1f} ms, n={len(times)})")


def per_update(repeat: int, cycles: int = 5000) -> tuple[float, float]:
    """Median µs of the nominal model's ABA derivatives and of the compiled EKF step, on the sim arm."""
    lp = load_profile("sim")
    obs = make_observer("ekf-eso", lp.profile, load_robot(lp), 1e-3)
    zero = np.zeros(obs.n)
    obs.update(zero, zero)
    acc, j_q, j_v = obs.dyn.accel_derivatives(obs.q, obs.qd, zero)

    def derivatives():
        for _ in range(cycles):
            obs.dyn.accel_derivatives(obs.q, obs.qd, zero)

    def step():
        for _ in range(cycles):
            ekf_step(obs.x, obs.P, acc, j_q, j_v, zero, obs.Q, obs.r, obs.dt, obs.Ft, *obs._work)

    return (statistics.median(timed(derivatives, repeat)) / cycles * 1e6,
            statistics.median(timed(step, repeat)) / cycles * 1e6)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        lp = load_profile("sim", [f"log.dir={tmp}", f"duration_s={args.duration}"])
        result = Experiment(lp, "e-e-nftsmc").run()
        run_s = result.simulated_s
        print(f"recorded {result.outcome.cycles} cycles ({run_s:g} s of run) in {result.wall_s:.2f} s wall: "
              f"{run_s / result.wall_s:.1f}× real time, plant and loop included")
        log = read_log(result.log_path)
        replay_log(log)  # compile or load the kernels once, outside the timings
        show("replay compute (observer+control)", timed(lambda: replay_log(log), args.repeat), run_s)
        outs = iter(Path(tmp) / f"replay-{i}.mcap" for i in range(10_000))
        show("read + replay + write", timed(lambda: replay(result.log_path, out=next(outs)), args.repeat), run_s)
        hilctl = Path(sys.executable).with_name("hilctl")
        show("hilctl replay (command)", timed(lambda: subprocess.run(
            [str(hilctl), "replay", str(result.log_path), "--out", str(next(outs))], check=True,
            capture_output=True), args.repeat), run_s)
        derivatives, step = per_update(args.repeat)
        print(f"one EKF-ESO update: ABA derivatives {derivatives:.1f} µs + compiled EKF step {step:.1f} µs "
              f"(median); 200× real time at 1 kHz leaves 5 µs a cycle for everything")


if __name__ == "__main__":
    main()
