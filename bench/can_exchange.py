"""Where a CAN exchange's time goes, the emulated arm in its own process over hilctl's Unix-socket bus.

    python bench/can_exchange.py [--profile canbus-fd] [--seconds 5] [--set KEY=VALUE]

Runs bench/can_loop.py with bench/exchange_probe/ on PYTHONPATH: its sitecustomize stamps the calls that
bound each phase, in the host and in the arm's process (CLOCK_MONOTONIC, one clock for both), and this
script prints each phase's median, p90 and p99 over the run's cycles:

    encode      the host's driver builds the cycle's frames (CanPlant.exchange up to discard_stale)
    discard     discard_stale: a look for replies that came after the last deadline
    send        the commands encoded and written to the socket, one packet
    to the arm  from the write until the arm's process has read the packet (its wake-up)
    arm         the arm answers the frames (the emulated motors, the ground truth published)
    back        from the arm's write until the host has read the replies (the host's wake-up)
    decode      the replies decoded and logged, the exchange done

Only profiles whose emulated arm is served on hilctl-unix (CAN FD: canbus-fd) are probed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PHASES = ("encode", "discard", "send", "to the arm", "arm", "back", "decode", "whole exchange")


def load(path: str) -> list[tuple[str, int]]:
    with open(path) as f:
        return [(phase, int(t)) for phase, t in (line.split() for line in f)]


def phases(host: list[tuple[str, int]], child: list[tuple[str, int]]) -> np.ndarray:
    """(cycles, phases) in µs: each host exchange, matched with the arm's packet after its send and the
    arm's reply after that."""
    arm_in = np.array([t for p, t in child if p == "packet"])
    arm_out = np.array([t for p, t in child if p == "reply"])
    rows, cycle = [], None
    for phase, t in host:
        if phase == "exchange":
            cycle = {"exchange": t}
        elif cycle is not None and phase == "exchanged":
            if {"discard", "discarded", "send", "sent", "packet"} <= cycle.keys():
                i = np.searchsorted(arm_in, cycle["sent"] - 50_000)  # the arm may read before send returns
                j = np.searchsorted(arm_out, arm_in[i]) if i < len(arm_in) else len(arm_out)
                if j < len(arm_out) and arm_out[j] < cycle["packet"]:
                    c = cycle
                    rows.append((c["discard"] - c["exchange"], c["discarded"] - c["discard"], c["sent"] - c["send"],
                                 arm_in[i] - c["sent"], arm_out[j] - arm_in[i], c["packet"] - arm_out[j],
                                 t - c["packet"], t - c["exchange"]))
            cycle = None
        elif cycle is not None and phase not in cycle:
            cycle[phase] = t
    return np.array(rows, float) / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="canbus-fd")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "probe")
        path = [str(HERE / "exchange_probe"), os.environ.get("PYTHONPATH")]
        env = {**os.environ, "HILCTL_PROBE_OUT": out, "PYTHONPATH": os.pathsep.join(filter(None, path))}
        command = [sys.executable, str(HERE / "can_loop.py"), "--profile", args.profile, "--seconds", str(args.seconds)]
        for item in args.set:
            command += ["--set", item]
        run = subprocess.run(command, env=env, capture_output=True, text=True)
        print(run.stdout.strip() or run.stderr.strip())
        if not (os.path.exists(out + ".host") and os.path.exists(out + ".child")):
            sys.exit("no probe records: is this profile's emulated arm on hilctl-unix (bus.fd: true)?")
        table = phases(load(out + ".host"), load(out + ".child"))
    if not len(table):
        sys.exit("no whole exchange was recorded")
    print(f"\n{len(table)} exchanges, µs:        p50     p90     p99")
    for name, column in zip(PHASES, table.T, strict=True):
        p50, p90, p99 = np.percentile(column, [50, 90, 99])
        print(f"  {name:16s} {p50:8.0f} {p90:7.0f} {p99:7.0f}")


if __name__ == "__main__":
    main()
