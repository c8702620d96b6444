"""How long `hilctl report` takes on a 10-minute 1 kHz log (600,000 cycles, with ground truth).

    python bench/report_speed.py [--cycles N] [--repeat R]

Writes a synthetic log once (random values, the real writer and format), then times, R times each:
read_log alone, read_log + analyse, and the whole `hilctl report` command (interpreter start included).
Prints the median and the spread; the machine is shared and noisy, so trust medians, not single runs.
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
from timing import timed

from hilctl.log import RunLog
from hilctl.log_reader import read_log
from hilctl.report import analyse


def write_log(path: Path, cycles: int) -> None:
    rng = np.random.default_rng(0)
    meta = {"controller": "e-e-nftsmc", "observer": "ekf-eso", "plant": "sim", "transient_s": "2.0",
            "torque_limit": ",".join(["150.0"] * 3 + ["28.0"] * 3)}
    with RunLog(path, 6, True, meta, lossless=True) as log:
        row = np.zeros((len(log.fields), 6))
        for k in range(cycles):
            row[:] = rng.standard_normal(row.shape) if k % 1000 == 0 else row * 0.999
            log.write_cycle(k, k * 1e-3, row)


def show(name: str, times: list[float]) -> None:
    print(f"{name:28s} median {statistics.median(times):6.2f} s   (min {min(times):.2f}, max {max(times):.2f}, "
          f"n={len(times)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=600_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "long.mcap"
        start = time.perf_counter()
        write_log(path, args.cycles)
        print(f"wrote {args.cycles} cycles ({path.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - start:.1f} s")
        show("read_log", timed(lambda: read_log(path), args.repeat))
        show("read_log + analyse", timed(lambda: analyse(read_log(path)), args.repeat))
        hilctl = Path(sys.executable).with_name("hilctl")
        show("hilctl report (command)", timed(
            lambda: subprocess.run([str(hilctl), "report", str(path)], check=True, capture_output=True), args.repeat))


if __name__ == "__main__":
    main()
