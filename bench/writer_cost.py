"""What the run log's writer costs beside a real-time loop: CPU time per cycle, the loop's and the writer's.

    python bench/writer_cost.py [--rate 1000] [--seconds 4] [--frames 12] [--writer thread process]

A loop thread here does what a CAN run's loop does for the log each cycle — `--frames` CAN frames on
/can/frames (a CAN FD run at 1 kHz: six commands and six replies), one /hil/timing record and one
/hil/cycle row — then sleeps until the next period. Each writer is measured in turn:
- `thread`: the writer on a thread of this process (what a stepped run uses). Its CPU time is
  interpreter time the loop may wait for.
- `process`: the writer in a process of its own (what a run on the wall clock uses). Its CPU time is
  another process's, and shares no interpreter with the loop.
Printed per writer: the loop's own CPU per cycle for the hand-over, and the writer's CPU per cycle.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

from hilctl.log import RunLog
from hilctl.log_format import FRAMES_TOPIC, TIMING_TOPIC


def children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def measure(own_process: bool, rate: float, seconds: float, frames: int) -> tuple[float, float]:
    """(loop's CPU, writer's CPU) per cycle, in µs."""
    n, dt = int(rate * seconds), 1.0 / rate
    msgs = [can.Message(arbitration_id=j % 6 + 1, data=bytes(8), is_extended_id=False, is_fd=True,
                        bitrate_switch=True) for j in range(frames)]
    with tempfile.TemporaryDirectory() as tmp:
        children = children_cpu()
        log = RunLog(Path(tmp) / "cost.mcap", 6, False, {}, extra_topics=(TIMING_TOPIC, FRAMES_TOPIC),
                     own_process=own_process)
        writer = next((t for t in threading.enumerate() if t.native_id == log.writer_thread()), None)
        writer_cpu = time.clock_gettime(time.pthread_getcpuclockid(writer.ident)) if writer else 0.0
        row = np.random.default_rng(0).standard_normal((len(log.fields), 6))
        loop_cpu, start = time.thread_time(), time.monotonic()
        for k in range(n):
            t = k * dt
            for i, m in enumerate(msgs):
                log.frame(t, "tx" if i < len(msgs) // 2 else "rx", m)
            log.record(TIMING_TOPIC, t, {"k": k, "t": t, "lateness": 0.0, "read": 5e-4, "observe": 2e-5,
                                         "control": 2e-5, "shape": 1e-5, "write": 3e-5, "missed": 0})
            log.write_cycle(k, t, row)
            time.sleep(max(0.0, start + (k + 1) * dt - time.monotonic()))
        loop_cpu = time.thread_time() - loop_cpu
        if writer:
            writer_cpu = time.clock_gettime(time.pthread_getcpuclockid(writer.ident)) - writer_cpu
        log.close()  # waits for the writer: a process's CPU time is counted once it has been waited for
        if not writer:
            writer_cpu = children_cpu() - children
    return loop_cpu * 1e6 / n, writer_cpu * 1e6 / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--writer", nargs="+", choices=("thread", "process"), default=["thread", "process"])
    args = parser.parse_args()
    for kind in args.writer:
        loop, writer = measure(kind == "process", args.rate, args.seconds, args.frames)
        print(f"{kind:7s} {args.rate:g} Hz, {args.frames} frames a cycle: the loop's hand-over {loop:.0f} µs a cycle, "
              f"the writer's CPU {writer:.0f} µs a cycle" + (" (this interpreter's)" if kind == "thread" else
                                                              " (its own process)"))


if __name__ == "__main__":
    main()
