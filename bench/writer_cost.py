"""What the run log's writer thread costs beside a real-time loop: its CPU time per cycle.

    python bench/writer_cost.py [--rate 1000] [--seconds 4] [--frames 12]

A loop thread here does what a CAN run's loop does for the log each cycle — `--frames` /can/frames
records (a CAN FD run at 1 kHz: six commands and six replies), one /hil/timing record and one
/hil/cycle row — then sleeps until the next period. The writer thread runs as in a real-time run (its
0.5 ms poll). Printed: the writer's CPU time per cycle in all, the part spent writing cycles and
records, and the loop thread's own CPU per cycle for the hand-over. The writer holds the interpreter
for most of its CPU time: what it spends there, the loop may wait for.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import can
import numpy as np

from hilctl.experiment import frame_record
from hilctl.log import RunLog
from hilctl.log_format import FRAMES_TOPIC, TIMING_TOPIC


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--frames", type=int, default=12)
    args = parser.parse_args()
    cpu: dict[str, float] = {"writing": 0.0}

    def timed(method):
        def wrapper(self, *a):
            t = time.thread_time()
            method(self, *a)
            cpu["writing"] += time.thread_time() - t
        return wrapper

    run = RunLog._run

    def whole(self):
        t = time.thread_time()
        run(self)
        cpu["writer"] = time.thread_time() - t

    RunLog._run = whole
    for name in ("_write_cycles", "_write_records"):  # (an older writer wrote records inline: not counted)
        if hasattr(RunLog, name):
            setattr(RunLog, name, timed(getattr(RunLog, name)))
    n, dt = int(args.rate * args.seconds), 1.0 / args.rate
    msgs = [can.Message(arbitration_id=j % 6 + 1, data=bytes(8), is_extended_id=False, is_fd=True,
                        bitrate_switch=True) for j in range(args.frames)]
    with tempfile.TemporaryDirectory() as tmp:
        log = RunLog(Path(tmp) / "cost.mcap", 6, False, {}, extra_topics=(TIMING_TOPIC, FRAMES_TOPIC))
        row = np.random.default_rng(0).standard_normal((len(log.fields), 6))
        loop_cpu, start = time.thread_time(), time.monotonic()
        for k in range(n):
            t = k * dt
            for i, m in enumerate(msgs):
                log.record(FRAMES_TOPIC, t, frame_record(t, "tx" if i < len(msgs) // 2 else "rx", m))
            log.record(TIMING_TOPIC, t, {"k": k, "t": t, "lateness": 0.0, "read": 5e-4, "observe": 2e-5,
                                         "control": 2e-5, "shape": 1e-5, "write": 3e-5, "missed": 0})
            log.write_cycle(k, t, row)
            time.sleep(max(0.0, start + (k + 1) * dt - time.monotonic()))
        loop_cpu = time.thread_time() - loop_cpu
        log.close()
    us = 1e6 / n
    print(f"{args.rate:g} Hz, {args.frames} frames a cycle, {n} cycles: the writer's CPU {cpu['writer'] * us:.0f} µs "
          f"a cycle (writing {cpu['writing'] * us:.0f}, the rest its poll); the loop's hand-over "
          f"{loop_cpu * us:.0f} µs a cycle")


if __name__ == "__main__":
    main()
