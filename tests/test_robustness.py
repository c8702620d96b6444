"""Robustness: bad input, faults during a run and interruptions end cleanly, with nothing lost and nothing
unsafe. docs/SAFETY.md's table names these tests (tests/test_safety_doc.py keeps the two in step).

CAN runs use the emulated arm in lockstep, as in tests/test_can.py. That every motor was disabled by hilctl
is read from the emulated arm itself: all joints disabled, none of them by its CAN-timeout watchdog.
"""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mcap.reader
import numpy as np
import orjson
import pytest
from cli_calls import hilctl, sole_error_line, start, wait_for_log

from hilctl.errors import RunLogFailed
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.profile import load_profile
from hilctl.safety import Shaper, Supervisor

MIT_DISABLE = bytes.fromhex("fffffffffffffffd")
N = 6
CAN_PROFILES = ["canbus", "canbus-cia402"]
STALE = r"no feedback from joint"
MODELS = Path(__file__).parents[1] / "hilctl" / "models"


def frames(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"])]


def mit_disabled_ids(path: Path) -> set[int]:
    return {f["id"] for f in frames(path) if f["dir"] == "tx" and bytes.fromhex(f["data"]) == MIT_DISABLE}


# CAN runs here are in lockstep (hilctl.lockstep): the emulated arm answers inside the exchange on a stepped
# clock, so an injected fault is the only thing that can stop a run, at the profiles' own 400 Hz and 3 stale
# cycles, on any machine. The emulated motors' own CAN-timeout watchdog (0.1 s in the profiles) is out of the
# way (10 s): a motor disabled at the end then shows that hilctl's stop sequence disabled it. (It would trip
# otherwise where a joint's replies stop: the MIT stop sequence waits the driver's 0.25 s reply timeout for
# the zero-torque replies before it sends the disable frames.)
def emulated(tmp_path: Path, profile: str, *overrides: str, duration: float = 1.5) -> Experiment:
    lp = load_profile(profile, [f"log.dir={tmp_path}", f"duration_s={duration}", "driver.params.watchdog_s=10",
                                *overrides])
    return Experiment(lp, "e-e-nftsmc", emulate="lockstep")


# The CLI's runs (`--emulate`: the arm in its own process, on the wall clock) at 100 Hz with replies awaited
# for 4.1 ms and 10 stale cycles: a slow or busy machine delays replies by milliseconds (tests/test_can.py's
# WALL_CLOCK), which must not stop a run before the signal these tests send.
CAN_RUN = ["-p", "canbus", "--emulate", "--yes", "--set", "rate_hz=100", "--set", "bus.reply_timeout_s=null",
           "--set", "safety.max_stale_cycles=10"]


def assert_stopped_safely(exp: Experiment, result, reason: str) -> None:
    """The run ended on a fault whose reason matches, the log is complete up to it with the fault in
    /hil/events, and hilctl's stop sequence (not the motors' watchdog) disabled every motor."""
    outcome = result.outcome
    assert outcome.fault and not outcome.interrupted and re.search(reason, outcome.reason), outcome.reason
    log = read_log(result.log_path)
    assert log.complete and 0 < len(log.k) == outcome.cycles
    faults = [e for e in log.events if e["kind"] == "fault"]
    stops = [e for e in log.events if e["kind"] == "stop"]
    assert len(faults) == 1 and re.search(reason, faults[0]["reason"]) and stops[0]["reason"] == faults[0]["reason"]
    if exp.plant_kind.on_bus:
        arm = exp.session.arm
        assert not any(arm.enabled(j) for j in range(N)), "a motor was left enabled"
        assert arm.watchdog_trips == 0, "the watchdog, not hilctl, disabled a motor"
        if log.metadata["driver"] == "mit":
            assert mit_disabled_ids(result.log_path) == {1, 2, 3, 4, 5, 6}


def five_joint_urdf(tmp_path: Path) -> Path:
    """arm6_dm without its last joint, link and tool flange: a valid 5-joint arm."""
    text = (MODELS / "arm6_dm.urdf").read_text()
    text = re.sub(r'\s*<joint name="wrist_3_joint".*?</joint>', "", text, flags=re.S)
    text = re.sub(r'\s*<link name="wrist_3_link">.*?</link>', "", text, flags=re.S)
    text = re.sub(r'\s*<joint name="tool0_fixed_joint".*?</joint>', "", text, flags=re.S)
    text = re.sub(r'\s*<link name="tool0" />', "", text)
    path = tmp_path / "five.urdf"
    path.write_text(text)
    return path


def inverted_urdf(tmp_path: Path) -> Path:
    text = (MODELS / "ur5.urdf").read_text()
    first = re.search(r'<limit lower="(?P<lo>[^"]+)" upper="(?P<hi>[^"]+)"', text)
    text = text.replace(first.group(0), f'<limit lower="{first["hi"]}" upper="{first["lo"]}"', 1)
    path = tmp_path / "inverted.urdf"
    path.write_text(text)
    return path


# --- 1. bad input: one line naming what and where, exit 2, no traceback, no log --------------------------

CAN = ["-p", "canbus", "--emulate", "--yes"]
BAD_INPUT = {
    # id: (arguments, texts the error line must contain); TMP is replaced by the test's folder
    "wrong-type": (["--set", "rate_hz=fast"], ["--set rate_hz=fast", "valid number"]),
    "rate-zero": (["--set", "rate_hz=0"], ["--set rate_hz=0", "greater than 0"]),
    "rate-negative": (["--set", "rate_hz=-400"], ["--set rate_hz=-400", "greater than 0"]),
    "unknown-observer": (["--set", "observer.kind=nope"], ["--set observer.kind=nope", "'ekf-eso'"]),
    "rate-over-bus-capacity": ([*CAN, "--set", "rate_hz=1000"], ["--set rate_hz=1000", "at most 493 Hz"]),
    "unknown-driver": ([*CAN, "--set", "driver.name=nope"], ["--set driver.name=nope", "unknown driver 'nope'",
                                                            "cia402, mit"]),
    "missing-urdf": (["--set", "robot.urdf=TMP/none.urdf"], ["robot URDF not found", "TMP/none.urdf"]),
    "invalid-urdf": (["--set", "robot.urdf=TMP/broken.urdf"], ["invalid URDF TMP/broken.urdf", "XML_ERROR"]),
    "inverted-limits": (["--set", "robot.urdf=TMP/inverted.urdf"],
                        ["TMP/inverted.urdf", "shoulder_pan_joint", "inverted position limits"]),
    "urdf-joints-differ-from-driver": ([*CAN, "--set", "robot.urdf=TMP/five.urdf", "--set", "robot.armature=0.01",
                                        "--set", "plant.friction.viscous=0", "--set", "plant.friction.coulomb=0",
                                        "--set", "safety.torque_limit=3"],
                                       ["canbus.yaml", "driver.params.command_ids", "list of 5", "has 5 joints"]),
    "fault-on-a-joint-that-does-not-exist": ([*CAN, "--set", "emulator.faults.silent={9: 1.0}"],
                                             ["--set emulator.faults.silent={9: 1.0}", "joint 9 does not exist"]),
    "log-dir-not-a-directory": (["--set", "log.dir=/dev/full/logs"],
                                ["--set log.dir=/dev/full/logs", "cannot write logs", "Not a directory"]),
}


@pytest.mark.parametrize("case", BAD_INPUT)
def test_bad_input_is_one_line_exit_2_and_leaves_no_log(tmp_path, case):
    """Each error names the problem and where, before any log (or log folder) exists. The other bad-input
    cases (malformed YAML, unknown key, zero duration, unknown controller, …) are in test_cli/test_profile."""
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link")
    inverted_urdf(tmp_path)
    five_joint_urdf(tmp_path)
    args, expected = BAD_INPUT[case]
    args = [a.replace("TMP", str(tmp_path)) for a in args]
    log_dir = tmp_path / "logs"
    if not any(a.startswith("log.dir=") for a in args):
        args += ["--set", f"log.dir={log_dir}"]
    call = hilctl("run", *args, "--duration", "0.05", cwd=tmp_path)
    assert call.code == 2, f"exit {call.code}\n{call.out}\n{call.err}"
    line = sole_error_line(call)
    for text in expected:
        assert text.replace("TMP", str(tmp_path)) in line, (text, line)
    assert not log_dir.exists() and not list(tmp_path.rglob("*.mcap"))


def test_a_joint_silent_before_torque_is_refused_by_the_preflight(tmp_path):
    """Joint 3 never answers: the preflight table shows it, torque is not enabled, no log is started."""
    call = hilctl("run", *CAN, "--set", "emulator.faults.silent={3: 0.0}", "--set", f"log.dir={tmp_path / 'logs'}",
                  cwd=tmp_path)
    assert call.code == 2
    assert "preflight failed for elbow_joint: not enabling torque" in sole_error_line(call)
    assert re.search(r"elbow\S*\s+│\s+no\b", call.out), call.out
    assert not list(tmp_path.rglob("*.mcap"))


def test_a_failed_bring_up_is_a_fault_in_the_log_and_its_report(tmp_path):
    """Past the preflight (here skipped, as the library allows on the virtual bus), a joint that does not answer
    (its configuration registers, the first thing the bring-up reads) fails the bring-up: the log has no
    cycles, its fault event says why, so does the report."""
    exp = emulated(tmp_path, "canbus", "emulator.faults.silent={3: 0.0}")
    result = exp.run()
    assert result.outcome.fault and "bring-up failed" in result.outcome.reason
    log = read_log(result.log_path)
    assert log.complete and len(log.k) == 0
    assert [e["kind"] for e in log.events][:2] == ["fault", "stop"]
    assert "no answer to a register request (RID 10 CTRL_MODE) from joint 3 (ESC_ID 0x003)" in log.events[0]["reason"]
    assert not any(exp.session.arm.enabled(j) for j in range(N))
    call = hilctl("report", str(result.log_path), "--json", "-", cwd=tmp_path)
    assert call.code == 0, call.err
    report = json.loads(call.out)
    assert report["cycles"] == 0 and "bring-up failed" in report["faults"][0]["reason"]


def test_a_start_outside_the_joint_limits_is_a_fault(tmp_path):
    call = hilctl("run", "--set", "plant.q0=[7, 0, 0, 0, 0, 0]", "--set", f"log.dir={tmp_path}", cwd=tmp_path)
    assert call.code == 1 and "Traceback" not in call.err
    assert "joint 1 position 7.0000 rad outside its limits" in call.err
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert [e["kind"] for e in log.events] == ["start", "fault", "stop"]
    assert "joint 1 position 7.0000 rad outside its limits" in log.events[1]["reason"]
    # The one cycle is logged, with the position that tripped the fault, and no torque was applied.
    assert log.complete and list(log.k) == [0] and log.fields["q_meas"][0, 0] == pytest.approx(7.0, abs=1e-3)
    assert np.all(log.fields["tau_applied"] == 0)


# --- 2. faults during a run -------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", CAN_PROFILES)
def test_replies_of_the_wrong_length_stop_the_run_safely(tmp_path, profile):
    """Joint 3's replies lose a byte from 0.5 s (emulator time): each is a typed decode error, counted
    malformed and never taken as feedback, so the joint goes stale and the run stops."""
    exp = emulated(tmp_path, profile, "emulator.faults.malformed={3: 0.5}")
    result = exp.run()
    assert_stopped_safely(exp, result, f"{STALE} 3 ")
    assert result.replies.malformed > 0


@pytest.mark.parametrize("profile", CAN_PROFILES)
def test_replies_from_an_unexpected_id_stop_the_run_safely(tmp_path, profile):
    """Joint 3 replies on the next arbitration ID from 0.5 s, which is joint 4's. MIT (Damiao) replies carry
    the motor's ID nibble, so they are rejected as malformed; a CiA 402 TPDO carries no node ID, so it is
    taken as a second reply of joint 4 in that cycle (counted late). Either way joint 3 goes stale."""
    exp = emulated(tmp_path, profile, "emulator.faults.wrong_id={3: 0.5}")
    result = exp.run()
    assert_stopped_safely(exp, result, f"{STALE} 3 ")
    counts = result.replies
    assert (counts.malformed if profile == "canbus" else counts.late) > 0, counts


@pytest.mark.parametrize("profile", CAN_PROFILES)
def test_a_dead_emulated_arm_stops_the_run_safely(tmp_path, profile):
    """The whole arm stops answering at 0.5 s: stale feedback stops the run and the stop sequence still
    sends zero torque and disable to every motor (this emulated arm still hears them; a dead real one
    relies on its own CAN-timeout watchdog, see docs/SAFETY.md)."""
    exp = emulated(tmp_path, profile, "emulator.faults.die_at_s=0.5")
    result = exp.run()
    assert_stopped_safely(exp, result, STALE)


@pytest.mark.parametrize("profile", CAN_PROFILES)
def test_a_burst_of_late_replies_stops_the_run_safely(tmp_path, profile):
    """From 0.5 s every reply comes 2.2 ms late: past the 1.9 ms reply deadline, inside the 2.5 ms period. Each
    cycle waits out its deadline and counts the replies missing; the next exchange discards them as late
    instead of taking them for fresh feedback, and the run stops on stale feedback."""
    exp = emulated(tmp_path, profile, "emulator.faults.late_from_s=0.5", "emulator.faults.late_s=0.0022")
    result = exp.run()
    assert_stopped_safely(exp, result, STALE)
    assert result.replies.missing >= 10


def nan_from_cycle(monkeypatch, exp: Experiment, k_bad: int, joint: int) -> None:
    """The test hook: the controller's torque turns NaN on one joint from cycle k_bad on. It replaces the
    controller's call from the loop's Python, so the run takes every cycle there (a simulation's compiled
    stretches call the law's kernel itself)."""
    exp.stretches = None
    controller = exp.parts["controller"]
    real, calls = controller.compute, [0]

    def compute(*args):
        tau, e, s = real(*args)
        calls[0] += 1
        if calls[0] > k_bad:
            tau = tau.copy()
            tau[joint] = np.nan
        return tau, e, s

    monkeypatch.setattr(controller, "compute", compute)


@pytest.mark.parametrize("profile", ["sim", "canbus"])
def test_a_non_finite_controller_torque_is_caught_before_it_is_sent(tmp_path, monkeypatch, profile):
    """The shaper's finite check (not the driver's last line of defence) stops the run at the cycle of the
    NaN: every logged torque is finite, and on CAN every motor is disabled."""
    if profile == "sim":
        exp = Experiment(load_profile(profile, [f"log.dir={tmp_path}", "duration_s=1.0"]), "e-e-nftsmc")
    else:
        exp = emulated(tmp_path, profile, duration=1.0)
    nan_from_cycle(monkeypatch, exp, k_bad=50, joint=1)
    result = exp.run()
    assert_stopped_safely(exp, result, r"non-finite controller torque on joint\(s\) \[2\]")
    log = read_log(result.log_path)
    # 50 cycles, then the 51st: logged with the NaN its controller asked for, and nothing applied.
    assert result.outcome.cycles == 51 and np.all(np.isfinite(log.fields["tau_applied"]))
    assert np.isnan(log.fields["tau_ctrl"][-1, 1]) and np.all(np.isfinite(log.fields["tau_ctrl"][:-1]))
    assert np.all(log.fields["tau_applied"][-1] == 0)


class _FillsUp:
    """A file that takes `room` bytes, then fails as a full disk does."""

    def __init__(self, f, room: int):
        self._f, self.room = f, room

    def write(self, data) -> int:
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def test_a_full_log_destination_stops_a_can_run_safely(tmp_path, monkeypatch):
    """The log's disk fills mid-run (the test hook: hilctl.log's create_exclusive gives a file with 120 kB of
    room): the loop sees the writer's failure, stops the run and disables every motor; the error says so (the
    log cannot) and exits 1 like any fault; the log is readable up to the failure."""
    import hilctl.log

    create = hilctl.log.create_exclusive
    monkeypatch.setattr(hilctl.log, "create_exclusive", lambda path: _FillsUp(create(path), 120_000))
    exp = emulated(tmp_path, "canbus", duration=10.0)
    with pytest.raises(RunLogFailed) as info:
        exp.run()
    message = str(info.value)
    assert "No space left on device" in message and "the run was stopped after" in message and "\n" not in message
    assert info.value.exit_code == 1
    arm = exp.session.arm
    assert not any(arm.enabled(j) for j in range(N)) and arm.watchdog_trips == 0
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert not log.complete and len(log.k) > 0
    stopped_after = int(re.search(r"stopped after (\d+) cycles", message)[1])
    assert len(log.k) < stopped_after


def log_writer_processes() -> list[int]:
    """This process's children that are log writers (`python -m hilctl.log_writer`)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue  # not a process, or gone
        if int(stat.rsplit(")", 1)[1].split()[1]) == os.getpid() and b"hilctl.log_writer" in cmdline:
            found.append(int(entry.name))
    return found


@pytest.mark.wallclock
def test_a_log_writer_process_that_dies_stops_a_can_run_safely(tmp_path):
    """A run on the wall clock writes its log from a process of its own. Killed mid-run (here at the first
    progress report, 1 s in), it is the run's log error: the loop stops the run and disables every motor, and
    the error says how the run ended (the log cannot)."""
    lp = load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=10", "rate_hz=100", "bus.reply_timeout_s=null",
                                 "safety.max_stale_cycles=10", "driver.params.watchdog_s=10"])
    exp = Experiment(lp, "e-e-nftsmc", emulate="thread")
    killed = []

    def kill_the_writer(k: int) -> None:
        if not killed:
            (writer,) = log_writer_processes()
            os.kill(writer, signal.SIGKILL)
            killed.append(k)

    with pytest.raises(RunLogFailed) as info:
        exp.run(kill_the_writer)
    message = str(info.value)
    assert "the log writer process failed (killed by signal 9)" in message, message
    assert "the run was stopped after" in message and "\n" not in message and info.value.exit_code == 1
    assert int(re.search(r"stopped after (\d+) cycles", message)[1]) < 1000
    arm = exp.session.arm
    assert not any(arm.enabled(j) for j in range(N)) and arm.watchdog_trips == 0


@pytest.mark.skipif(not hasattr(__import__("resource"), "RLIMIT_FSIZE"), reason="needs RLIMIT_FSIZE")
def test_a_log_file_that_cannot_grow_stops_the_run_with_the_reason_on_screen(tmp_path):
    """The run's file-size limit (RLIMIT_FSIZE, 400 kB) stands in for a full disk in a real `hilctl run`:
    exit 1, the reason on one line, no traceback, and `hilctl report` recovers the cycles written before."""
    import resource

    def limit_file_size():
        resource.setrlimit(resource.RLIMIT_FSIZE, (400_000, 400_000))

    call = hilctl("run", "--duration", "5", "--set", f"log.dir={tmp_path}", cwd=tmp_path, preexec_fn=limit_file_size)
    assert call.code == 1, call.err
    line = sole_error_line(call)
    assert "cannot write log" in line and "File too large" in line and "the run was stopped after" in line
    (path,) = tmp_path.glob("*.mcap")
    report = hilctl("report", str(path), "--json", str(tmp_path / "r.json"), cwd=tmp_path)
    assert report.code == 0 and "cut short" in report.err
    recovered = json.loads((tmp_path / "r.json").read_text())["cycles"]
    assert 0 < recovered < int(re.search(r"stopped after (\d+) cycles", line)[1])


class _AlwaysLate:
    """A real-time clock (to the loop) that reports every cycle as past its deadline (a machine far too
    slow), stepping the lockstep run's time underneath."""

    realtime, lateness, missed, missed_now = True, 0.0, 0, 0

    def __init__(self, clock):
        self._clock = clock
        self.overran = False

    def wait_next(self) -> None:
        self._clock.wait_next()
        self.overran = True

    def __getattr__(self, name):
        return getattr(self._clock, name)


def test_consecutive_missed_deadlines_stop_the_run_safely(tmp_path):
    exp = emulated(tmp_path, "canbus")
    exp.parts["clock"] = _AlwaysLate(exp.parts["clock"])
    result = exp.run()
    assert_stopped_safely(exp, result, "10 consecutive cycles missed their deadline")
    assert result.outcome.cycles == 11  # each cycle checks the one before: the 11th sees the 10th overrun


# --- 3. interruptions -------------------------------------------------------------------------------------


@pytest.mark.wallclock
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_or_sighup_mid_can_run_disables_the_motors_and_closes_the_log(tmp_path, sig):
    """SIGTERM (a service manager, `kill`) and SIGHUP (a closed terminal, a dropped ssh session) end a CAN run
    like Ctrl-C: exit 130 within a few seconds, every motor disabled, the log complete with the reason."""
    proc = start("run", *CAN_RUN, "--duration", "30", "--set", f"log.dir={tmp_path}", cwd=tmp_path)
    path = wait_for_log(proc, tmp_path, min_bytes=20_000)  # a chunk of cycles on disk: well inside the loop
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 130 and "Traceback" not in err, err
    log = read_log(path)
    assert log.complete and 0 < len(log.k) < 3000
    assert next(e for e in log.events if e["kind"] == "stop")["reason"] == f"interrupted ({sig.name})"
    assert mit_disabled_ids(path) == {1, 2, 3, 4, 5, 6}


@pytest.mark.wallclock
@pytest.mark.parametrize("profile", ["sim", "canbus"])
def test_after_sigkill_report_recovers_the_log(tmp_path, profile):
    """SIGKILL cannot be caught: the log is left without its summary. `hilctl report` reads every complete
    chunk, warns that the file was cut short and says how many cycles it recovered."""
    extra = CAN_RUN if profile == "canbus" else []
    proc = start("run", *extra, "--duration", "60", "--set", f"log.dir={tmp_path}", cwd=tmp_path)
    try:
        path = wait_for_log(proc, tmp_path, min_bytes=150_000)  # a few chunks on disk
    finally:
        proc.kill()
        proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    report = hilctl("report", str(path), "--json", str(tmp_path / "r.json"), cwd=tmp_path)
    assert report.code == 0, report.err
    recovered = json.loads((tmp_path / "r.json").read_text())
    assert f"was cut short; recovered {recovered['cycles']} cycles" in report.err
    assert recovered["complete"] is False and recovered["cycles"] > 0
    log = read_log(path)
    # (info events may come first: what real-time tuning could not do, e.g. SCHED_FIFO without privileges)
    assert len(log.k) == recovered["cycles"] and [e["kind"] for e in log.events if e["kind"] != "info"][:1] == ["start"]


def test_a_ctrl_c_while_the_held_signals_handlers_go_back_leaves_every_one_back(monkeypatch):
    """A Ctrl-C whose handler runs (and raises) as soon as its handler is back, before the others are:
    SIGTERM and SIGHUP must not stay with the handler that only notes them, which would swallow them."""
    from hilctl import loop

    def mine(signum, frame):
        pass

    before = {s: signal.signal(s, mine) for s in loop.HELD_SIGNALS}
    real, phase = signal.signal, []

    def interrupted_once(signum, handler):
        old = real(signum, handler)
        if phase == ["block done"]:  # the first handler put back
            phase.append(signum)
            raise KeyboardInterrupt
        return old

    try:
        monkeypatch.setattr(signal, "signal", interrupted_once)
        with pytest.raises(KeyboardInterrupt):
            with loop.signals_held():
                phase.append("block done")
        monkeypatch.undo()
        assert {s: signal.getsignal(s) for s in loop.HELD_SIGNALS} == {s: mine for s in loop.HELD_SIGNALS}
    finally:
        monkeypatch.undo()
        for s, handler in before.items():
            signal.signal(s, handler)


def test_a_ctrl_c_during_the_stop_sequence_waits_until_the_motors_are_disabled(tmp_path, monkeypatch):
    """A Ctrl-C that arrives while the motors are being shut down (here: sent by the shut-down itself) is held
    until the sequence, the stop event and the log's closing are done, then interrupts."""
    exp = emulated(tmp_path, "canbus", duration=0.3)
    real, done = exp.host.shut_down, []

    def shut_down(transport):
        os.kill(os.getpid(), signal.SIGINT)
        # A fixed sleep kept on purpose: not a wait for a condition but a window in which a Python-level
        # handler, were the signal not held, would run (and raise) before the motors are shut down. There is
        # nothing to poll for: what is tested is that nothing happens here.
        time.sleep(0.05)
        real(transport)
        done.append(True)

    monkeypatch.setattr(exp.host, "shut_down", shut_down)
    # Ctrl-C raises KeyboardInterrupt here whatever this process inherited or ran before (a job started in
    # the background of a shell inherits SIGINT ignored); the test puts the handler back, as conftest asks.
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    interrupted = False
    try:
        exp.run()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGINT, before)
    assert done == [True], "the stop sequence did not reach the motors' shut-down"
    assert interrupted, "the Ctrl-C held during the stop sequence was not raised after it"
    assert not any(exp.session.arm.enabled(j) for j in range(N))
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and [e["kind"] for e in log.events][-2:] == ["stop", "info"]
    assert mit_disabled_ids(path) == {1, 2, 3, 4, 5, 6}


# --- shaping and supervision (hilctl/safety.py), unit by unit ---------------------------------------------

LIMITS = dict(tau_max=[10.0, 5.0], q_min=[-1.0, -1.0], q_max=[1.0, 1.0], v_max=[2.0, 2.0])


def shaper(rate_limit=None) -> Shaper:
    return Shaper(LIMITS["tau_max"], LIMITS["q_min"], LIMITS["q_max"], LIMITS["v_max"], 0.001, rate_limit)


def test_the_shaper_limits_each_joints_torque_with_its_sign():
    tau = shaper().shape(np.array([25.0, -7.0]), np.zeros(2), np.zeros(2))
    assert tau.tolist() == [10.0, -5.0]


@pytest.mark.parametrize("q, qd, tau_in, tau_out", [
    ([1.0, -1.0], [0.0, 0.0], [3.0, -3.0], [0.0, 0.0]),  # at the limits: outward torque is cut
    ([1.0, -1.0], [0.0, 0.0], [-3.0, 3.0], [-3.0, 3.0]),  # pushing back passes
    ([0.0, 0.0], [2.5, -2.5], [3.0, -3.0], [0.0, 0.0]),  # over the velocity limit: only braking passes
    ([0.0, 0.0], [2.5, -2.5], [-3.0, 3.0], [-3.0, 3.0]),
])
def test_the_shaper_passes_only_push_back_torque_at_a_limit(q, qd, tau_in, tau_out):
    assert shaper().shape(np.array(tau_in), np.array(q), np.array(qd)).tolist() == tau_out


def test_the_rate_limit_bounds_each_step_but_never_pushes_outward_at_a_limit():
    s = shaper(rate_limit=1000.0)  # 1 N·m per 1 ms cycle
    assert s.shape(np.array([5.0, -5.0]), np.zeros(2), np.zeros(2)).tolist() == [1.0, -1.0]
    assert s.shape(np.array([5.0, -5.0]), np.zeros(2), np.zeros(2)).tolist() == [2.0, -2.0]
    # Now at the upper limit: the rate limit would keep +1 N·m outward on joint 1; it is cut to zero at once.
    assert s.shape(np.array([5.0, -5.0]), np.array([1.0, 0.0]), np.zeros(2)).tolist() == [0.0, -3.0]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_the_shaper_refuses_a_non_finite_torque(bad):
    from hilctl.errors import SafetyFault

    with pytest.raises(SafetyFault, match=r"non-finite controller torque on joint\(s\) \[2\]"):
        shaper().shape(np.array([0.0, bad]), np.zeros(2), np.zeros(2))


@pytest.mark.parametrize("q, qd, e, reason", [
    ([1.06, 0.0], [0.0, 0.0], [0.0, 0.0], "joint 1 position 1.0600 rad outside its limits"),
    ([0.0, -1.06], [0.0, 0.0], [0.0, 0.0], "joint 2 position -1.0600 rad outside its limits"),
    ([0.0, 0.0], [0.0, -2.6], [0.0, 0.0], "joint 2 velocity -2.600 rad/s over its limit"),
    ([0.0, 0.0], [0.0, 0.0], [0.0, 0.25], "joint 2 tracking error 0.2500 rad over 0.2 rad"),
    ([np.nan, 0.0], [0.0, 0.0], [0.0, 0.0], "joint 1 position is not finite"),
    ([0.0, 0.0], [0.0, np.inf], [0.0, 0.0], "joint 2 velocity is not finite"),
])
def test_the_supervisor_faults_past_a_limit_and_on_non_finite_feedback(q, qd, e, reason):
    from hilctl.errors import SafetyFault

    sup = Supervisor(LIMITS["q_min"], LIMITS["q_max"], LIMITS["v_max"], 0.05, 0.5, 0.2)
    sup.check(np.zeros(2), np.zeros(2), np.zeros(2))  # inside everything: no fault
    sup.check(np.array([1.04, -1.04]), np.array([2.4, -2.4]), np.array([0.19, -0.19]))  # inside the margins
    with pytest.raises(SafetyFault, match=re.escape(reason)):
        sup.check(np.array(q), np.array(qd), np.array(e))


# --- on screen --------------------------------------------------------------------------------------------


def test_a_warning_with_an_exception_is_one_line_without_its_traceback():
    """What the drivers log when a stop step fails (e.g. the bus refuses the disable frames) reaches stderr
    as one line: `hilctl run` installs this formatter."""
    import logging

    from hilctl.cli import OneLineFormatter

    try:
        raise OSError(105, "No buffer space available")
    except OSError:
        record = logging.LogRecord("hilctl_drivers.mit", logging.ERROR, __file__, 1, "MIT shut-down: %s failed",
                                   ("disabling the motors",), sys.exc_info())
    text = OneLineFormatter().format(record)
    assert text == ("hilctl: error: MIT shut-down: disabling the motors failed "
                    "(OSError: [Errno 105] No buffer space available)")


_COMPILED_AT_ENABLE = """
import sys
from hilctl import controllers, observers, safety, stats, trajectory
from hilctl.experiment import Experiment
from hilctl.plants.can import CanPlant
from hilctl.plants.sim import SimPlant
from hilctl.profile import load_profile

# The kernels a cycle of the shipped arms calls (a serial chain: the EKF-ESO and the law each one
# compiled call with the dynamics inside, hilctl.rigidbody).
kernels = (observers.ekf_eso_update, controllers.nftsmc_torque, safety.first_violation, safety.shape_torque,
           trajectory.sample_sine, stats.accumulate)
if sys.argv[1] != "sim":  # an arm on a bus starts with a blend from its measured pose
    kernels += (trajectory.blend_rows,)
for plant in (SimPlant, CanPlant):
    def start_and_look(self, start=plant.start):
        print("uncompiled at enable:", [k.__name__ for k in kernels if not k.signatures])
        return start(self)
    plant.start = start_and_look
lp = load_profile(sys.argv[1], [f"log.dir={sys.argv[2]}", "duration_s=0.05"])
Experiment(lp, "e-e-nftsmc", emulate=sys.argv[1] != "sim").run()
"""


@pytest.mark.parametrize("profile", ["sim", "canbus"])
def test_kernels_are_compiled_before_the_first_enable(tmp_path, profile):
    """A fresh interpreter compiles (or loads from the cache) every compute kernel before the plant is
    started, so no first cycle of an enabled arm waits for Numba. Fresh, because a kernel compiled by an
    earlier test in this process would hide the fault."""
    proc = subprocess.run([sys.executable, "-c", _COMPILED_AT_ENABLE, profile, str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "uncompiled at enable: []" in proc.stdout, proc.stdout
