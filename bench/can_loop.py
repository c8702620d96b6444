"""The CAN loop against the emulated arm, at a CAN profile's rate.

    python bench/can_loop.py [--profile canbus] [--seconds 60] [--emulator process|thread] [--set KEY=VALUE]

Runs what `hilctl run --profile canbus --emulate` runs: the host loop here, the emulated arm in a process of
its own (`--emulator thread`: in this one, on python-can's virtual bus), and prints the run's lateness
figures, missed periods and reply success rate, the exchange and compute times of a cycle (observer +
controller + shaping) from the log's /hil/timing, and the first 20 cycles against the steady state.
"""

from __future__ import annotations

import argparse
import tempfile

import numpy as np

from hilctl import experiment
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.profile import load_profile


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="canbus")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a profile override")
    parser.add_argument("--emulator", default="process", choices=["process", "thread"],
                        help="the emulated arm in its own process (what --emulate does), or in this one")
    parser.add_argument("--switch-interval-us", type=float, default=experiment.GIL_SWITCH_S * 1e6)
    args = parser.parse_args()
    experiment.GIL_SWITCH_S = args.switch_interval_us * 1e-6
    with tempfile.TemporaryDirectory() as tmp:
        lp = load_profile(args.profile, [f"log.dir={tmp}", f"duration_s={args.seconds}", *args.set])
        result = Experiment(lp, lp.profile.controllers[0], emulate=args.emulator).run()
        t = result.outcome.timing
        log = read_log(result.log_path)
        compute = log.timing["observe"] + log.timing["control"] + log.timing["shape"]
        us = 1e6
        print(f"{args.profile} at {lp.profile.rate_hz:g} Hz for {args.seconds:g} s, GIL switch interval "
              f"{args.switch_interval_us:g} µs: {result.outcome.reason}")
        print(f"  lateness  mean {t['mean'] * us:.0f} µs  std {t['std'] * us:.0f}  p50 {t['p50'] * us:.0f}  "
              f"p99 {t['p99'] * us:.0f}  max {t['max'] * us:.0f} µs;  missed periods {t['missed']}")
        print(f"  exchange  p50 {np.median(log.timing['read']) * us:.0f} µs  p99 "
              f"{np.percentile(log.timing['read'], 99) * us:.0f} µs;  compute p50 {np.median(compute) * us:.0f} µs "
              f"p99 {np.percentile(compute, 99) * us:.0f} µs")
        # A first cycle as fast as the thousandth: the first 20 cycles against the steady state's p99.
        cycle = log.timing["read"] + compute + log.timing["write"]
        steady = np.percentile(cycle[20:], 99) if cycle.size > 40 else float("nan")
        print(f"  first 20  cycle max {cycle[:20].max() * us:.0f} µs, lateness max "
              f"{log.timing['lateness'][:20].max() * us:.0f} µs;  steady-state cycle p99 {steady * us:.0f} µs")
        c = result.replies
        print(f"  replies   {c.success_rate:.3%} of {c.expected} ({c.missing} missing, {c.late} late)")
        for note in result.notes:
            print(f"  note: {note}")


if __name__ == "__main__":
    main()
