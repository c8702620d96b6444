"""The CAN path end to end: driver, transport, loop and safety against the emulated arm.

What a fault test checks — which fault stops a run, when, that every motor got its disable frame, the
reply counts — runs in lockstep (hilctl.lockstep): the emulated arm answers inside the exchange and the
loop's clock is stepped, so the verdict is the same on a machine ten times slower. A few end-to-end runs
use the wall clock against the emulated arm in its own process, as `hilctl run --emulate` does, at a rate
and with bounds a slow machine holds (the reasoning is at each). Over a real SocketCAN bus: test_vcan.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import mcap.reader
import numpy as np
import orjson
import pytest
from cli_calls import HILCTL

from hilctl.canrun import can_interfaces_available
from hilctl.errors import ProfileError
from hilctl.experiment import Experiment
from hilctl.lockstep import LockstepClock
from hilctl.log_reader import read_log
from hilctl.profile import load_profile
from hilctl.report import analyse

DISABLE = bytes.fromhex("fffffffffffffffd")
PERIOD = 1 / 400  # the CAN profiles' rate

# Wall-clock runs against the arm in its own process: 100 Hz, replies awaited 4.1 ms (the default for the
# period: the frames' 1.62 ms on the wire plus a quarter period), 10 stale cycles (100 ms) before a fault.
# Measured on the 2-core development machine, the exchange through the child process takes p50 0.8 ms and
# p99 1.4 ms idle; under a CPU quota of half a core (cgroup cpu.max, for host and arm together, in 1 ms
# slices) p50 1.3 ms and p99 3.6 ms at 100 Hz, 100 % of the replies inside 4.1 ms; a machine ten times
# slower than that has 100 ms of silence before a fault. The profiles' own 400 Hz and 3 stale cycles are
# what the lockstep tests hold the loop to; real-time figures at the profiles' rate are bench/can_loop.py's.
WALL_CLOCK = ["rate_hz=100", "bus.reply_timeout_s=null", "safety.max_stale_cycles=10"]


def run(tmp_path, *overrides, duration=1.5, profile="canbus", emulate="lockstep"):
    lp = load_profile(profile, [f"log.dir={tmp_path}", f"duration_s={duration}", *overrides])
    return Experiment(lp, "e-e-nftsmc", emulate=emulate).run()


def frames(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"])]


def disabled_ids(path: Path) -> set[int]:
    return {f["id"] for f in frames(path) if f["dir"] == "tx" and bytes.fromhex(f["data"]) == DISABLE}


# --- lockstep: behaviour, the same on any machine ---------------------------------------------------------


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_the_emulated_arm_tracks_in_lockstep(tmp_path, profile):
    """400 Hz for 3 s: 1200 cycles, every reply on time, the arm follows the blended reference within 15 mrad
    on every joint, and nothing sits at the torque limit.

    15 mrad: the wrists carry ~0.02 N·m, four steps of the motors' 12-bit torque code (4.9 mN·m), so
    quantisation alone costs a few mrad there (measured: 1–5 mrad mean, ≤ 12 mrad peak)."""
    result = run(tmp_path, duration=3.0, profile=profile)
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    assert len(log.k) == result.outcome.cycles == 1200 and list(log.k) == list(range(1200))
    assert log.has_truth() and log.metadata["emulated"] == "true" and log.metadata["emulator"] == "lockstep"
    err = np.abs(log.fields["q_des"] - log.fields["q_true"])
    assert np.all(err.max(axis=0) < 15e-3), err.max(axis=0)
    limit = np.array([float(x) for x in log.metadata["torque_limit"].split(",")])
    at_limit = np.mean(np.abs(log.fields["tau_applied"]) >= limit * 0.999, axis=0)
    assert np.all(at_limit < 0.01), at_limit
    counts = result.replies
    assert counts.missing == counts.late == counts.malformed == 0 and counts.expected == 6 * 1199
    dirs = {f["dir"] for f in frames(result.log_path)}
    assert dirs == {"tx", "rx"} and log.frames >= 12 * len(log.k)
    assert log.metadata["driver"] == {"canbus": "mit", "canbus-cia402": "cia402"}[profile]


class SkippingClock(LockstepClock):
    """A lockstep clock that skips periods after the given cycles (counted from 0 as they run), as a
    real-time clock does when the machine falls behind (the arm's physics follows the stepped time
    through the skipped ones)."""

    def __init__(self, dt, time, skips: dict[int, int]):
        super().__init__(dt, time)
        self.skips, self.cycles = skips, 0

    def wait_next(self) -> None:
        skip = self.skips.get(self.cycles, 0)
        self.cycles += 1
        self.k += skip
        self.missed, self.missed_now = self.missed + skip, skip
        super().wait_next()


def test_skipped_periods_early_in_a_run_leave_the_tracking_as_it_was(tmp_path):
    """Two or three periods skipped after each of cycles 3–10 (a slow machine's first cycles, at 100 Hz with
    gains for 400 Hz): the motors hold their torque and the arm moves on meanwhile, and the observer
    predicts across the skipped periods, so the run completes and tracks within 50 mrad, as without skips
    (20 mrad measured without, 23 with these). An observer that took each measurement as one period's
    (a velocity two to three times the arm's) drove the shoulder past its velocity limit within 13 cycles
    of the same skips, on the wall clock as here."""
    lp = load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=2.0", *WALL_CLOCK])
    experiment = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    lockstep = experiment.parts["clock"]
    skips = {k: 2 + k % 2 for k in range(3, 11)}
    experiment.parts["clock"] = SkippingClock(lockstep.dt, lockstep.time, skips)
    result = experiment.run()
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    assert len(log.k) == 200 - sum(skips.values()) and int(np.diff(log.k).max()) == 4
    err = np.abs(log.fields["q_des"] - log.fields["q_true"])
    assert np.all(err.max(axis=0) < 50e-3), err.max(axis=0)


def test_a_command_computed_before_a_stall_is_never_sent_after_it(tmp_path):
    """The loop checks for a stall when a cycle begins; one that strikes later in the cycle (a SIGSTOP, a
    frozen machine) is caught by the plant just before the send. Here the stepped time jumps 1 s after
    cycle 50 (a lockstep clock, which the loop's own check does not watch): the next exchange sends no
    command, the run stops on the stall, and after the jump only zero torque and disable frames go out, to
    every motor."""
    lp = load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=2.0", *WALL_CLOCK])
    experiment = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    lockstep = experiment.parts["clock"]
    experiment.parts["clock"] = SkippingClock(lockstep.dt, lockstep.time, {50: 100})
    result = experiment.run()
    assert result.outcome.fault and "the loop stalled" in result.outcome.reason, result.outcome.reason
    assert "not sent" in result.outcome.reason
    tx = [f for f in frames(result.log_path) if f["dir"] == "tx"]
    jumped = read_log(result.log_path).t[50] + 0.5
    after = [f for f in tx if f["t"] > jumped]
    assert after and {f["data"] for f in after} <= {"7fff7ff0000007ff", DISABLE.hex()}, after
    assert disabled_ids(result.log_path) == {1, 2, 3, 4, 5, 6}


def test_a_lockstep_run_is_the_same_run_every_time(tmp_path):
    """Two runs of one profile give the same frames at the same times and the same trajectory, bit for bit:
    nothing in lockstep depends on the machine."""
    a = run(tmp_path / "a", "emulator.faults.silent={4: 0.7}")
    b = run(tmp_path / "b", "emulator.faults.silent={4: 0.7}")
    assert a.outcome.reason == b.outcome.reason and a.outcome.cycles == b.outcome.cycles
    assert frames(a.log_path) == frames(b.log_path)
    la, lb = read_log(a.log_path), read_log(b.log_path)
    assert all(np.array_equal(la.fields[k], lb.fields[k]) for k in la.fields)


def test_a_joint_that_stops_answering_stops_the_run_safely(tmp_path):
    """Joint 3 goes silent at 0.5 s: the run stops on the third cycle without its reply (max_stale_cycles
    = 3), the fault is in the log, and every motor got its disable frame."""
    result = run(tmp_path, "emulator.faults.silent={3: 0.5}")
    assert result.outcome.fault and "no feedback from joint 3 for 3 cycles" in result.outcome.reason
    log = read_log(result.log_path)
    assert [e["kind"] for e in log.events][:3] == ["start", "fault", "stop"]
    rx3 = [f["t"] for f in frames(result.log_path) if f["dir"] == "rx" and f["id"] == 0x13]  # MST_ID 3
    # The last reply came in the last exchange before 0.5 s; three exchanges without it follow, the
    # third of which faults. That cycle is logged too, the last, with no torque applied.
    assert log.t[-1] - max(rx3) == pytest.approx(3 * PERIOD, abs=1e-9)
    fault = next(e for e in log.events if e["kind"] == "fault")
    assert fault["detail"] == f"cycle {log.k[-1]}" and fault["t"] == log.t[-1]
    assert np.all(log.fields["tau_applied"][-1] == 0) and np.any(log.fields["tau_applied"][-2] != 0)
    assert disabled_ids(result.log_path) == {1, 2, 3, 4, 5, 6}


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_a_motor_fault_flag_stops_the_run(tmp_path, profile):
    result = run(tmp_path, "emulator.faults.motor_fault={2: [0.5, overcurrent]}", profile=profile)
    assert result.outcome.fault and "joint 2 reports a motor fault" in result.outcome.reason
    log = read_log(result.log_path)
    fault = next(e for e in log.events if e["kind"] == "fault")
    assert "joint 2" in fault["reason"] and 0.5 - 2 * PERIOD < log.t[-1] < 0.5 + 2 * PERIOD


def test_a_silent_drive_stops_a_cia402_run(tmp_path):
    result = run(tmp_path, "emulator.faults.silent={5: 0.5}", profile="canbus-cia402")
    assert result.outcome.fault and "no feedback from joint 5 for 3 cycles" in result.outcome.reason
    assert 0.5 < read_log(result.log_path).t[-1] <= 0.5 + 3 * PERIOD


def test_late_replies_are_counted_not_used_as_fresh(tmp_path):
    """Replies held back by 2.2 ms from 0.5 s arrive after the cycle's 1.9 ms deadline and before the next
    exchange: every cycle counts its six replies missing, and the next exchange discards them as late instead
    of taking them for fresh feedback, so the run stops on stale feedback three cycles later. (A reply late
    by more than a whole period cannot be told from a fresh one: neither MIT nor a CiA 402 TPDO without a
    SYNC counter carries a sequence number.)"""
    result = run(tmp_path, "emulator.faults.late_from_s=0.5", "emulator.faults.late_s=0.0022")
    assert result.outcome.fault and "no feedback from joint 1 for 3 cycles" in result.outcome.reason
    counts = result.replies
    assert counts.missing == 18 and counts.late == 12, counts  # the third cycle's replies come after the stop


def test_a_rate_the_bus_cannot_carry_is_refused_with_what_would_fit(tmp_path):
    with pytest.raises(ProfileError) as err:
        Experiment(load_profile("canbus", [f"log.dir={tmp_path}", "rate_hz=1000"]), "e-e-nftsmc", emulate=True)
    msg = str(err.value)
    assert "--set rate_hz=1000" in msg and "162%" in msg and "at most 493 Hz" in msg
    assert not list(tmp_path.glob("*.mcap"))


def test_the_cia402_hosts_heartbeat_counts_in_the_bus_load(tmp_path):
    """The host's heartbeat goes out beside the cycles (one data byte: 44 + 8 + 3 + 10 stuff bits = 65 at
    worst) every quarter of the drives' consumer time, 63 ms (25 periods of 2.5 ms, rounded up to a
    millisecond): 65 · 2.5 / 15.75 = 10.32 bits of each 400 Hz cycle, on top of its 1435. So at 80 % of
    1 Mbit/s, 553 Hz fits (800000 / 1445.3), where 557 Hz would without the heartbeat."""
    from hilctl.canrun import bits_per_cycle, make_driver

    lp = load_profile("canbus-cia402")
    host = make_driver(lp, 6)
    assert host.bits_per_cycle() == 1435
    assert bits_per_cycle(lp, host) == pytest.approx(1435 + 65 * 2.5 / 15.75, abs=1e-9)
    for rate, fits in ((553, True), (555, False)):
        sets = [f"log.dir={tmp_path}", f"rate_hz={rate}", "bus.reply_timeout_s=0.0016"]
        if fits:
            Experiment(load_profile("canbus-cia402", sets), "e-e-nftsmc", emulate="lockstep").close()
        else:
            with pytest.raises(ProfileError, match="at most 553 Hz"):
                Experiment(load_profile("canbus-cia402", sets), "e-e-nftsmc", emulate="lockstep")


def test_the_emulated_motors_disable_themselves_when_commands_stop():
    """The emulated arm's CAN-timeout watchdog on a stepped clock: an enabled motor that hears nothing for
    longer than watchdog_s is disabled at the first physics step past it, and says so as a fault."""
    from hilctl.builders import load_robot, make_plant
    from hilctl.emulator import EmulatedArm
    from hilctl.lockstep import SteppedTime

    lp = load_profile("canbus", [])
    time_ = SteppedTime()
    arm = EmulatedArm(make_plant(lp, load_robot(lp), 1e-3), watchdog_s=0.1, clock=time_)
    arm.start()
    arm.set_enabled(0, True)
    arm.set_torque(0, 0.5)
    time_.advance_to(0.1)
    arm.advance_to(time_())
    assert arm.enabled(0) and arm.watchdog_trips == 0
    time_.advance_to(0.1015)
    arm.advance_to(time_())
    assert not arm.enabled(0) and arm.watchdog_trips == 1 and arm.fault(0) == "communication lost"
    assert arm.state(0)[2] == 0.0


def test_an_arm_on_a_stepped_clock_moves_through_a_jump_one_on_the_wall_clock_skips_it():
    """A lockstep host that skipped periods jumps the stepped time: the arm (max_catch_up_steps None)
    integrates every physics step of the jump, as if it had been advanced step by step. On the wall clock
    an arm that far behind is a stalled emulator: it skips to the clock and takes one step."""
    from hilctl.builders import load_robot, make_plant
    from hilctl.emulator import MAX_CATCH_UP_STEPS, EmulatedArm
    from hilctl.lockstep import SteppedTime

    lp = load_profile("canbus", [])
    robot = load_robot(lp)

    def arm_after(jumps: list[float], catch_up):
        time_ = SteppedTime()
        arm = EmulatedArm(make_plant(lp, robot, 1e-3), clock=time_, max_catch_up_steps=catch_up)
        arm.start()
        arm.set_enabled(1, True)
        arm.set_torque(1, -2.0)
        for t in jumps:
            time_.advance_to(t)
            arm.advance_to(time_())
        return arm.state(1)

    jump = (MAX_CATCH_UP_STEPS + 30) * 1e-3
    stepwise = arm_after([k * 1e-3 for k in range(1, MAX_CATCH_UP_STEPS + 31)], MAX_CATCH_UP_STEPS)
    assert arm_after([jump], None) == stepwise and abs(stepwise[1]) > 0.0
    skipped = arm_after([jump], MAX_CATCH_UP_STEPS)
    assert abs(skipped[1]) < abs(stepwise[1]) / 10  # one step's velocity, not fifty's


def test_the_emulated_arm_settles_its_heap_before_it_answers():
    """The emulated arm's full collection (≈ 0.15 s, several times that on a slow machine: longer than the
    host waits for its first register reply) is over before the arm answers a frame: ServedThread returns
    with the heap collected and frozen (the child process says it is ready only after the same)."""
    import gc

    from hilctl.canrun import ServedArm
    from hilctl.emulator import ServedThread

    gc.unfreeze()
    served = ServedArm(load_profile("canbus"), "virtual", f"settle-{os.getpid()}")
    thread = None
    try:
        assert gc.get_freeze_count() == 0
        thread = ServedThread(served.server, served.bus)
        assert gc.get_freeze_count() > 0
    finally:
        if thread is not None:
            thread.close()
        served.close()
        gc.unfreeze()


# --- the emulated arm in its own process, on the wall clock ----------------------------------------------


@pytest.mark.wallclock
def test_the_emulated_arm_in_its_own_process_tracks_on_the_wall_clock(tmp_path):
    """The form `hilctl run --emulate` uses: a child process serving socketcand on 127.0.0.1 (SocketCAN where a
    vcan0 is up), python-can's socketcand client in the run. 2 s at 100 Hz (see WALL_CLOCK): the run
    completes, every cycle that ran is logged once, the loop's timing is in the log and in the report, and
    the arm follows the reference within 50 mrad (at 100 Hz with gains tuned for 400 Hz the shoulder lags
    more than in lockstep's 400 Hz run: 21 mrad measured; tracking itself is the lockstep test's)."""
    result = run(tmp_path, *WALL_CLOCK, duration=2.0, emulate=True)
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    missed = result.outcome.timing["missed"]
    assert len(log.k) == result.outcome.cycles and 200 - missed <= len(log.k) <= 200
    assert "emulated arm, process" in log.metadata["bus"] and log.metadata["emulator"] == "process"
    err = np.abs(log.fields["q_des"] - log.fields["q_true"])
    assert np.all(err.max(axis=0) < 50e-3), err.max(axis=0)
    assert len(log.timing["lateness"]) == len(log.k) and np.all(np.isfinite(log.timing["read"]))
    timing = analyse(log).to_json()["timing"]
    assert timing["cycles"] == len(log.k) and timing["missed"] <= missed  # a skip after the last cycle is not logged
    assert timing["max"] == pytest.approx(result.outcome.timing["max"])


@pytest.mark.wallclock
def test_the_emulated_arm_on_python_cans_virtual_bus_in_this_process(tmp_path):
    """`--emulate --interface virtual`: the arm on a thread of the run's own process (for tests that want no
    second process; it shares the loop's interpreter, so only at a rate like WALL_CLOCK's)."""
    lp = load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=1.0", *WALL_CLOCK])
    result = Experiment(lp, "e-e-nftsmc", emulate=True, interface="virtual").run()
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    assert log.metadata["emulator"] == "thread" and "in this process" in log.metadata["bus"]
    assert disabled_ids(result.log_path) == {1, 2, 3, 4, 5, 6}


@pytest.mark.wallclock
def test_the_emulated_arm_process_dies_with_its_parent(tmp_path):
    """A host killed with SIGKILL leaves no emulator behind: the child gets the kernel's parent-death signal
    (and would see its stdin close). Waits for the child's readiness line, never a fixed time."""
    script = ("import sys, time\nfrom hilctl.profile import load_profile\n"
              "from hilctl.emulator_process import EmulatorProcess\n"
              "p = EmulatorProcess(load_profile('canbus', []), 'socketcand', 'can0', 6)\n"
              "p.wait_ready()\nprint(p.proc.pid, flush=True)\ntime.sleep(600)\n")
    host = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(host.stdout.readline())
    os.kill(child, 0)  # alive
    host.kill()
    host.wait()
    deadline = time.monotonic() + 60  # reaped by init at once; the bound only keeps a broken test from hanging
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(child, signal.SIGKILL)
    pytest.fail("the emulated arm outlived its parent")


def test_an_emulated_arm_started_early_goes_with_an_experiment_that_never_connects(tmp_path):
    """`--emulate` starts the arm's process while the kernels load, before the run connects; an experiment
    closed before that (bad input found later, a Ctrl-C) takes the process with it."""
    exp = Experiment(load_profile("canbus", [f"log.dir={tmp_path}"]), "e-e-nftsmc", emulate=True)
    child = exp._emulator.proc
    assert child.poll() is None
    exp.close()
    assert child.poll() is not None


@pytest.mark.wallclock
def test_hilctl_emulate_serves_a_run_in_another_terminal(tmp_path):
    """`hilctl emulate` (socketcand on 127.0.0.1, here on a free port) and `hilctl run --interface socketcand`
    as two commands: the run passes the preflight, completes, and the emulator stops cleanly on Ctrl-C."""
    emulator = subprocess.Popen([str(HILCTL), "emulate", "-p", "canbus", "--port", "0"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env={**os.environ, "COLUMNS": "250"})
    try:
        banner = emulator.stdout.readline()  # printed once the arm answers
        assert "emulating the mit arm of profile canbus on socketcand:can0 at 127.0.0.1:" in banner, banner
        connect = emulator.stdout.readline()
        port = connect.rsplit("bus.port=", 1)[1].split()[0]
        proc = subprocess.run([str(HILCTL), "run", "-p", "canbus", "--interface", "socketcand", "--yes",
                               "--duration", "1", "--set", f"bus.port={port}", "--set", f"log.dir={tmp_path}",
                               *[a for s in WALL_CLOCK for a in ("--set", s)]],
                              capture_output=True, text=True, timeout=300, env={**os.environ, "COLUMNS": "250"})
        assert proc.returncode == 0, proc.stderr
        assert "preflight · socketcand:can0" in proc.stdout and "Traceback" not in proc.stderr
    finally:
        emulator.send_signal(signal.SIGINT)
        out, err = emulator.communicate(timeout=30)
    assert emulator.returncode == 0 and "stopped; handled" in out and "Traceback" not in err, err


def test_an_unknown_driver_lists_the_known_ones(tmp_path):
    proc = subprocess.run([str(HILCTL), "run", "-p", "canbus", "--emulate", "--yes", "--set", "driver.name=nope",
                           "--set", f"log.dir={tmp_path}"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown driver 'nope'" in proc.stderr and "mit" in proc.stderr
    assert "Traceback" not in proc.stderr


def running_emulated(tmp_path, min_bytes: int, *overrides: str) -> subprocess.Popen:
    """`hilctl run --emulate` (60 s, WALL_CLOCK) once its log holds `min_bytes`: the readiness signal that its
    loop runs, never a fixed sleep."""
    sets = [*WALL_CLOCK, *overrides, f"log.dir={tmp_path}"]
    proc = subprocess.Popen([str(HILCTL), "run", "-p", "canbus", "--emulate", "--yes", "--duration", "60",
                             *[a for s in sets for a in ("--set", s)]],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        logs = list(tmp_path.glob("*.mcap"))
        if logs and logs[0].stat().st_size > min_bytes:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    return proc


@pytest.mark.wallclock
def test_ctrl_c_mid_run_disables_the_motors_and_closes_the_log(tmp_path):
    """`hilctl run --emulate` interrupted once its loop runs (the log holds a chunk of cycles: the readiness
    signal): exit 130, a complete log whose stop event says interrupted, a disable frame for every motor."""
    proc = running_emulated(tmp_path, 20_000)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and 0 < len(log.k) < 6000
    assert "interrupted" in next(e for e in log.events if e["kind"] == "stop")["reason"]
    assert disabled_ids(path) == {1, 2, 3, 4, 5, 6}


@pytest.mark.wallclock
def test_a_stopped_hilctl_run_resumes_into_the_stop_sequence(tmp_path):
    """`hilctl run --emulate` frozen with SIGSTOP for 2 s (the emulated arm, in its own process, goes on; its
    motors' watchdog is set out of the way, so what stops them is hilctl): on SIGCONT the next cycle is a
    stall fault before its exchange, the stop sequence disables every motor, and no command computed before
    the freeze is sent after it. The 2 s are the stimulus, not a wait."""
    # The stall is what is tested: the tracking-error fault is moved out of its way too (on a machine both
    # slow and busy a wrist's error passed the profile's 0.2 rad before the freeze; tracking has its own tests).
    proc = running_emulated(tmp_path, 200_000, "driver.params.watchdog_s=10", "safety.max_tracking_error=1.0")
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(2.0)
    os.kill(proc.pid, signal.SIGCONT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "the loop stalled" in err and "Traceback" not in err, err
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and "the loop stalled" in next(e for e in log.events if e["kind"] == "fault")["reason"]
    with open(path, "rb") as f:
        frames = [orjson.loads(m.data) for _, _, m in mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"])]
    # What was sent after the freeze: the commands after their longest silence, the 2 s. (Not after the last
    # logged cycle: a freeze inside a cycle's exchange makes the next one, the stall, logged at its own time
    # after the freeze, and the stop sequence's frames follow within a few ms of it.)
    tx = sorted((f for f in frames if f["dir"] == "tx"), key=lambda f: f["t"])
    gaps = [b["t"] - a["t"] for a, b in zip(tx, tx[1:], strict=False)]
    resumed = max(range(len(gaps)), key=gaps.__getitem__) + 1
    assert gaps[resumed - 1] > 1.5, gaps[resumed - 1]
    after = tx[resumed:]
    zero_torque, disable = "7fff7ff0000007ff", "fffffffffffffffd"
    assert {f["data"] for f in after} <= {zero_torque, disable}, after
    assert {f["id"] for f in after if f["data"] == disable} == {1, 2, 3, 4, 5, 6}


def test_a_real_bus_needs_a_can_capable_kernel_or_says_why(tmp_path):
    """Off the emulated arm (here socketcan on a kernel without AF_CAN) the error is one clear line."""
    if can_interfaces_available():
        pytest.skip("this kernel has CAN: the socketcan path is covered by tests/test_vcan.py")
    proc = subprocess.run([str(HILCTL), "run", "-p", "canbus", "--yes", "--interface", "socketcan", "--channel",
                           "vcan0", "--set", f"log.dir={tmp_path}"], capture_output=True, text=True)
    assert proc.returncode == 2 and "no CAN support" in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.mcap"))


# --- the transport and the socketcand server, unit by unit -----------------------------------------------


def test_a_listener_that_raises_never_kills_reception():
    from hilctl.plants.can import CanTransport

    host = can.Bus(interface="virtual", channel="listener-test", ignore_config=True)
    other = can.Bus(interface="virtual", channel="listener-test", ignore_config=True)
    transport = CanTransport(host)
    transport.start_reader()
    try:
        def explode(msg):
            raise RuntimeError("a buggy listener")

        transport._listeners.insert(0, explode)
        for i in range(5):
            other.send(can.Message(arbitration_id=0x100 + i, data=b"\x01", is_extended_id=False))
        got = []
        deadline = time.monotonic() + 30
        while len(got) < 5 and time.monotonic() < deadline:
            msg = transport._next(time.monotonic() + 0.1)
            if msg is not None:
                got.append(msg.arbitration_id)
        assert got == [0x100, 0x101, 0x102, 0x103, 0x104]
    finally:
        transport.close()
        other.shutdown()


class _FlakyBus:
    """A bus whose transmit queue is full for the first `full` sends (ENOBUFS / buffer full)."""

    def __init__(self, full: int):
        self.full, self.sent = full, []

    def send(self, msg, timeout=None):
        if self.full:
            self.full -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")
        self.sent.append(msg)


def test_a_full_transmit_queue_is_retried_with_bounded_back_off():
    from hilctl.plants.can import SEND_RETRIES, BusError, CanTransport, ReplyCounts

    transport = CanTransport.__new__(CanTransport)  # the send path only: no bus
    transport.sink, transport.counts, transport.fd = None, ReplyCounts(), False
    transport.bus = _FlakyBus(full=2)
    msg = can.Message(arbitration_id=1, data=b"\x00" * 8, is_extended_id=False)
    transport.send([msg])
    assert transport.bus.sent == [msg] and transport.counts.send_retries == 2
    transport.bus = _FlakyBus(full=100)
    with pytest.raises(BusError, match="retries"):
        transport.send([msg])
    assert transport.counts.send_retries == 2 + SEND_RETRIES  # bounded: SEND_RETRIES more, then an error


@pytest.fixture
def socketcand_pair():
    """hilctl's socketcand server and python-can's own client of the protocol, connected on 127.0.0.1."""
    import threading

    from hilctl.plants.can import open_bus
    from hilctl.socketcand import SocketcandServerBus

    server = SocketcandServerBus("can0", "127.0.0.1", 0)
    client: dict = {}
    connecting = threading.Thread(target=lambda: client.setdefault(
        "bus", open_bus("socketcand", "can0", 1_000_000, None, host="127.0.0.1", port=server.port)))
    connecting.start()
    while connecting.is_alive():  # the server answers the handshake from its recv
        server.recv(0.01)
    yield server, client["bus"]
    client["bus"].shutdown()
    server.shutdown()


def test_socketcand_carries_frames_both_ways_with_python_cans_client(socketcand_pair):
    """Standard and extended IDs, 0 to 8 data bytes, both directions, in order; several frames sent at once
    (one TCP write) arrive as several frames."""
    server, client = socketcand_pair
    sent = [can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
            can.Message(arbitration_id=0x001, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDEF0, data=b"\x00\xff\x10", is_extended_id=True)]
    client.send_batch(sent)
    got = [server.recv(5.0) for _ in sent]
    key = [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == key
    for msg in sent:
        server.send(msg)
    server.flush_tx()
    back = [client.recv(5.0) for _ in sent]
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in back] == key


def test_socketcand_frames_are_written_as_the_daemon_writes_them():
    """The daemon's raw-mode frame: `< frame ID SECONDS.USEC DATA >`, 3 or 8 upper-case hex ID digits and
    the data as one run of upper-case hex (python-can keeps only the first byte of a spaced form)."""
    from hilctl.socketcand import _frame_line, _parse_send

    assert _frame_line(can.Message(arbitration_id=0x11, data=bytes.fromhex("1180007ff7ff1a1c"),
                                   is_extended_id=False),
                       1.25) == "< frame 011 1.250000 1180007FF7FF1A1C >"
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    assert _frame_line(sync, 2.0) == "< frame 080 2.000000  >"
    assert _frame_line(can.Message(arbitration_id=0x12345, data=b"\x01", is_extended_id=True),
                       0.0) == "< frame 00012345 0.000000 01 >"
    msg = _parse_send("< send 001 8 7f ff 7f f0 0 0 7 ff >"[1:-1].split())
    assert (msg.arbitration_id, msg.is_extended_id) == (1, False)
    assert bytes(msg.data) == bytes([0x7F, 0xFF, 0x7F, 0xF0, 0, 0, 7, 0xFF])
    with pytest.raises(ValueError):
        _parse_send("send 001 3 1 2".split())  # DLC 3, two bytes


def test_the_truth_board_reads_whole_samples_only():
    """The shared-memory ground truth: what a reader gets is one sample as written, never half of two."""
    from hilctl.emulator_process import TruthBoard

    board = TruthBoard(6)
    reader = TruthBoard(6, os.dup(board.fd))
    for i in range(200):
        board.write(np.full(6, i), np.full(6, -i), np.full(6, 2 * i))
        q, v, d = reader.read()
        assert np.all(q == i) and np.all(v == -i) and np.all(d == 2 * i)
    board._a[0] += 1  # a writer killed mid-write leaves the sequence odd: the reader gives up with NaN
    assert all(np.all(np.isnan(x)) for x in reader.read())  # rather than hang the loop that asked
    board._a[0] += 1  # even again (the write finished after all): the next sample reads whole
    board.write(np.ones(6), np.ones(6), np.ones(6))
    assert np.all(reader.read()[2] == 1.0)
