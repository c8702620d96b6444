"""Throughput of `hilctl sweep --no-logs`: simulated seconds per wall second, 1 worker against 2.

    python bench/sweep_speed.py [--duration S] [--repeat R] [--workers 1,2] [--observer kf-eso] [--backend local]

A 100-point sweep of the sim profile with the given observer (default the cheaper KF-ESO): 10 values
of observer.kalman.omega0 × 10 seeds, each point `--duration` simulated seconds at 1 kHz. Each
measurement is a fresh sweep folder, timed around run_sweep (worker start-up included, interpreter
start and planning not); timing.csv gives each point's wall and CPU time, so the cost of one cycle,
and how much of the machine the workers had (CPU below wall: other processes took the cores).
Also measures one run of the same point in this process, without workers, as the floor per cycle,
and (`--command`) the same sweep as a whole `hilctl sweep … --no-logs` command: interpreter start,
imports, planning and worker start-up included, the figure issue 19 counts.
Prints medians; the machine is shared and noisy.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hilctl.experiment import Experiment
from hilctl.profile import load_profile
from hilctl.sweep import MemoryLog, run_sweep
from hilctl.sweep_folder import open_folder
from hilctl.sweep_plan import plan
from hilctl.sweep_spec import SweepSpec

OMEGAS = [40, 60, 80, 100, 120, 140, 160, 200, 250, 300]


def spec(observer: str, duration: float) -> SweepSpec:
    return SweepSpec(profile="sim", sets=[f"observer.kind={observer}"], grid={"observer.kalman.omega0": OMEGAS},
                     seeds=list(range(10)), duration_s=duration,
                     labels={"observer.kalman.omega0": "--grid observer.kalman.omega0"})


def one_sweep(observer: str, duration: float, workers: int, backend: str) -> tuple[float, float, float, float]:
    """(simulated s per wall s, wall s, median µs of wall and of CPU time per cycle inside the workers)."""
    sweep = plan(spec(observer, duration))
    with tempfile.TemporaryDirectory() as tmp:
        folder = open_folder(sweep, Path(tmp) / "sweep", no_logs=True)
        start = time.perf_counter()
        outcome = run_sweep(sweep, folder, no_logs=True, backend=backend, workers=workers)
        wall = time.perf_counter() - start
        with open(folder.path / "timing.csv", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    cycles = [float(r["simulated_s"]) * 1000 for r in rows]
    wall_cycle = statistics.median(float(r["wall_s"]) / c for r, c in zip(rows, cycles, strict=True)) * 1e6
    cpu_cycle = statistics.median(float(r["cpu_s"]) / c for r, c in zip(rows, cycles, strict=True)) * 1e6
    return outcome.simulated_s / wall, wall, wall_cycle, cpu_cycle


def whole_command(observer: str, duration: float, workers: int) -> float:
    """Simulated s per wall s of the same 100-point sweep as one `hilctl sweep` command."""
    hilctl = Path(sys.executable).with_name("hilctl")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [str(hilctl), "sweep", "-p", "sim", "--set", f"observer.kind={observer}", "--grid",
               "observer.kalman.omega0=" + ",".join(str(w) for w in OMEGAS), "--seeds", "10", "--duration",
               repr(duration), "--no-logs", "-j", str(workers), "--out", str(Path(tmp) / "sweep")]
        start = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        wall = time.perf_counter() - start
    return 100 * duration / wall


def in_process(observer: str, duration: float) -> float:
    """µs per cycle of one point run here, no worker, cycles kept in memory."""
    lp = load_profile("sim", [f"observer.kind={observer}"], {"duration_s": ("--duration", duration)})
    exp = Experiment(lp, "e-e-nftsmc")
    start = time.perf_counter()
    result = exp.run(log_path=Path("bench.mcap"), log_type=MemoryLog)
    return (time.perf_counter() - start) / result.outcome.cycles * 1e6


def dynamics_floor(repeat: int = 20_000) -> tuple[float, float]:
    """µs per cycle of the Pinocchio calls a KF-ESO cycle makes (RK4: 4 ABA; ground truth: ABA + RNEA;
    observer: ABA; controller: RNEA; d̂ = M0·â: RNEA + gravity), one point at a time and batched over
    100 points with Pinocchio's abaInParallel/rneaInParallel on one thread: what no Python can beat."""
    import pinocchio as pin

    from hilctl.builders import load_robot

    model = load_robot(load_profile("sim")).nominal
    data, rng = model.createData(), np.random.default_rng(0)
    q, v, tau = (rng.standard_normal(model.nv) for _ in range(3))
    start = time.perf_counter()
    for _ in range(repeat):
        for _ in range(6):
            pin.aba(model, data, q, v, tau)
        for _ in range(3):
            pin.rnea(model, data, q, v, tau)
        pin.computeGeneralizedGravity(model, data, q)
    single = (time.perf_counter() - start) / repeat * 1e6
    batch, pool = 100, pin.ModelPool(model, 1)
    Q, V, T = (np.asfortranarray(rng.standard_normal((model.nv, batch))) for _ in range(3))
    out = np.zeros((model.nv, batch), order="F")
    start = time.perf_counter()
    for _ in range(repeat // batch):
        for _ in range(6):
            pin.abaInParallel(1, pool, Q, V, T, out)
        for _ in range(4):
            pin.rneaInParallel(1, pool, Q, V, T, out)
    batched = (time.perf_counter() - start) / (repeat // batch) / batch * 1e6
    return single, batched


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0, help="simulated s per point (100 points)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--workers", default="1,2")
    parser.add_argument("--observer", default="kf-eso")
    parser.add_argument("--backend", default="local", choices=("local", "dask"))
    parser.add_argument("--command", action="store_true", help="only the whole `hilctl sweep` command")
    args = parser.parse_args()
    if args.command:
        for workers in (int(w) for w in args.workers.split(",")):
            rates = [whole_command(args.observer, args.duration, workers) for _ in range(args.repeat)]
            print(f"hilctl sweep --no-logs -j {workers} ({args.observer}, 100 × {args.duration:g} s): median "
                  f"{statistics.median(rates):.1f} simulated s per wall s (min {min(rates):.1f}, "
                  f"max {max(rates):.1f}), the whole command")
        return
    floor = statistics.median(in_process(args.observer, args.duration) for _ in range(args.repeat))
    print(f"one point in this process ({args.observer}, {args.duration:g} s): {floor:.0f} µs per cycle "
          f"= {1e6 / floor / 1000:.1f} simulated s per wall s on one core")
    single, batched = dynamics_floor()
    print(f"the dynamics alone (6 ABA, 3 RNEA, gravity): {single:.1f} µs per cycle one point at a time, "
          f"{batched:.1f} µs batched over 100 points = at most {1e3 / single:.0f} / {1e3 / batched:.0f} "
          "simulated s per wall s on one core")
    base = None
    for workers in (int(w) for w in args.workers.split(",")):
        runs = [one_sweep(args.observer, args.duration, workers, args.backend) for _ in range(args.repeat)]
        rate = statistics.median(r[0] for r in runs)
        base = base or rate
        print(f"{workers} worker(s), {args.backend}: median {rate:6.1f} simulated s per wall s "
              f"(min {min(r[0] for r in runs):.1f}, max {max(r[0] for r in runs):.1f}; "
              f"wall {statistics.median(r[1] for r in runs):.1f} s for {100 * args.duration:g} simulated s; "
              f"{statistics.median(r[2] for r in runs):.0f} µs wall and {statistics.median(r[3] for r in runs):.0f} µs "
              "CPU per cycle in the workers; "
              f"×{rate / base:.2f} of the first)")


if __name__ == "__main__":
    main()
