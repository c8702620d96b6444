"""The real-time clock's schedule on a fake time source: absolute deadlines, skipped periods counted, no
burst to catch up, and a stall is a fault before anything is sent. No test here reads the real clock."""

from __future__ import annotations

import numpy as np
import pytest

from hilctl.clock import RealTimeClock
from hilctl.errors import SafetyFault
from hilctl.safety import Supervisor

DT = 0.0025
TICK = 1e-7  # every look at the fake clock costs this: the spin before a deadline ends


class FakeTime:
    """perf_counter() and sleep() over a time that moves only when told (and by TICK a look)."""

    def __init__(self, t: float = 100.0):
        self.t = t
        self.sleeps: list[float] = []

    def perf_counter(self) -> float:
        self.t += TICK
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s

    def work(self, s: float) -> None:
        self.t += s


def started(fake: FakeTime) -> RealTimeClock:
    clock = RealTimeClock(DT, spin_s=200e-6, time_source=fake)
    clock.start()
    return clock


def test_deadlines_are_absolute_whatever_each_cycle_takes():
    """Cycles of uneven length (all shorter than a period) start on the grid start + k·dt, never at
    now + dt, so the work's jitter does not accumulate."""
    fake = FakeTime()
    clock = started(fake)
    for k, work in enumerate([0.0001, 0.002, 0.0005, 0.0024, 0.0], start=1):
        fake.work(work)
        clock.wait_next()
        assert clock.k == k and clock.missed_now == 0 and not clock.overran
        assert fake.t - (clock.t0 + k * DT) == pytest.approx(clock.lateness) and 0 <= clock.lateness < 1e-5
        assert clock.now() == k * DT  # the reference is sampled on the grid


def test_it_sleeps_until_shortly_before_the_deadline_then_spins():
    fake = FakeTime()
    clock = started(fake)
    fake.work(0.001)
    clock.wait_next()
    assert len(fake.sleeps) == 1 and fake.sleeps[0] == pytest.approx(DT - 0.001 - 200e-6, abs=1e-6)


def test_an_overrun_shorter_than_a_period_starts_the_next_cycle_at_once():
    """A cycle that ends past its deadline by less than a period: the next starts at once, late, counted as an
    overrun, nothing skipped; the one after is back on the grid (no burst)."""
    fake = FakeTime()
    clock = started(fake)
    fake.work(DT * 1.4)
    clock.wait_next()
    assert clock.k == 1 and clock.overran and clock.missed_now == 0 and clock.missed == 0
    assert clock.lateness == pytest.approx(0.4 * DT, abs=1e-6) and fake.sleeps == []
    fake.work(0.0001)
    clock.wait_next()
    assert clock.k == 2 and not clock.overran and clock.lateness < 1e-5


@pytest.mark.parametrize(("took", "skipped"), [(2.1, 2), (3.5, 3), (10.0, 10)])
def test_lost_periods_are_skipped_to_the_next_deadline_ahead_and_counted(took, skipped):
    """A cycle that takes `took` periods: every deadline it overran is counted missed, and the next cycle
    starts at the first deadline still ahead, on the grid — not at one already past."""
    fake = FakeTime()
    clock = started(fake)
    fake.work(took * DT)
    clock.wait_next()
    assert clock.missed_now == clock.missed == skipped and clock.k == 1 + skipped
    assert fake.t >= clock.t0 + clock.k * DT and clock.lateness < 1e-5
    assert clock.now() == clock.k * DT
    fake.work(0.0)
    clock.wait_next()
    assert clock.missed_now == 0 and clock.missed == skipped  # the run's count stays


def test_missed_periods_add_up_over_a_run():
    fake = FakeTime()
    clock = started(fake)
    for took in (0.5, 2.5, 0.5, 4.2, 0.1):
        fake.work(took * DT)
        clock.wait_next()
    assert clock.missed == 2 + 4


@pytest.mark.parametrize(("missed", "lateness", "stalls"),
                         [(5, 0.0, False), (6, 0.0, True), (0, 5.5 * DT, True), (3, 2.5 * DT, True), (0, 0.004, False)])
def test_a_gap_of_more_than_max_missed_periods_is_a_stall(missed, lateness, stalls):
    """Periods skipped, or a wake-up late by as much (a process stopped in its sleep: SIGSTOP, a frozen VM),
    past max_missed_periods (5 here) is a fault."""
    sup = Supervisor([-1.0], [1.0], [1.0], 0.05, 0.5, None, max_missed_periods=5)
    if stalls:
        with pytest.raises(SafetyFault, match="the loop stalled"):
            sup.check_gap(missed, lateness, DT)
    else:
        sup.check_gap(missed, lateness, DT)


def test_a_stalled_loop_stops_the_run_before_the_stale_command_goes_out(tmp_path):
    """A freeze of 50 periods between two cycles (the fake clock's SIGSTOP) on a lockstep CAN run: the cycle
    after it faults before its exchange, so the command computed before the freeze is never sent again; the
    stop sequence then sends zero torque and disables every motor."""
    import mcap.reader
    import orjson

    from hilctl.experiment import Experiment
    from hilctl.log_reader import read_log
    from hilctl.profile import load_profile

    lp = load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=1.0", "driver.params.watchdog_s=10"])
    exp = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    clock = exp.parts["clock"]

    class Freezes:
        realtime, lateness, overran = True, 0.0, False
        missed = missed_now = 0

        def __getattr__(self, name):
            return getattr(clock, name)

        def wait_next(self):
            clock.wait_next()
            self.missed_now = 50 if clock.k == 100 else 0

    exp.parts["clock"] = Freezes()
    result = exp.run()
    assert result.outcome.fault and "the loop stalled" in result.outcome.reason
    # 100 cycles, then the one that found the stall: logged, with no torque applied and nothing exchanged.
    assert result.outcome.cycles == 101
    log = read_log(result.log_path)
    assert log.k[-1] == 100 and np.all(log.fields["tau_applied"][-1] == 0)
    with open(result.log_path, "rb") as f:
        sent = [orjson.loads(m.data) for _, _, m in mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"])]
    tx = [f for f in sent if f["dir"] == "tx"]
    # After the 100th cycle: the stop sequence's zero-torque commands and disables only (6 + 6 frames).
    last_cycle_t = log.t[-2]
    after = [f for f in tx if f["t"] > last_cycle_t + 1e-9]
    zero_torque = "7fff7ff0000007ff"  # p and v mid-range, kp = kd = 0, τ mid-range (0 N·m)
    assert [f["data"] for f in after] == [zero_torque] * 6 + ["fffffffffffffffd"] * 6, after
    assert {f["id"] for f in after} == {1, 2, 3, 4, 5, 6}

