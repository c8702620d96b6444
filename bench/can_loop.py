"""The CAN loop against the emulated arm on python-can's virtual bus, at the canbus profile's rate.

    python bench/can_loop.py [--profile canbus] [--seconds 60] [--switch-interval-us 100]

Runs `hilctl run --profile canbus --emulate` in-process (host loop, emulated arm, both bus readers,
one interpreter) and prints the run's lateness figures, missed periods and reply success rate, and
the median compute time of a cycle (observer + controller + shaping) from the log's /hil/timing.
"""

from __future__ import annotations

import argparse
import tempfile

import numpy as np

from hilctl import experiment
from hilctl.experiment import Experiment
from hilctl.log import read_log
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
        c = result.replies
        print(f"  replies   {c.success_rate:.3%} of {c.expected} ({c.missing} missing, {c.late} late)")
        for note in result.notes:
            print(f"  note: {note}")


if __name__ == "__main__":
    main()
