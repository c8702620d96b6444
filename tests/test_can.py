"""The CAN path end to end: driver, transport, real-time loop and safety against the emulated arm on
python-can's in-process virtual bus. Over a real SocketCAN bus (vcan0, separate processes): test_vcan.py."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import mcap.reader
import numpy as np
import orjson
import pytest

from hilctl.canrun import can_interfaces_available
from hilctl.errors import ProfileError
from hilctl.experiment import Experiment
from hilctl.log import read_log
from hilctl.profile import load_profile
from hilctl.report import analyse

HILCTL = Path(sys.executable).with_name("hilctl")
DISABLE = bytes.fromhex("fffffffffffffffd")


def emulated_run(tmp_path, *overrides, duration=1.5, profile="canbus"):
    lp = load_profile(profile, [f"log.dir={tmp_path}", f"duration_s={duration}", *overrides])
    return Experiment(lp, "e-e-nftsmc", emulate=True).run()


def frames(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [orjson.loads(m.data) for _, _, m in mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"])]


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_the_emulated_arm_tracks_over_the_virtual_bus(tmp_path, profile):
    """400 Hz for 3 s: every cycle that ran is logged exactly once (skipped periods counted), the arm follows
    the blended reference within 15 mrad on every joint, and nothing sits at the torque limit.

    15 mrad: the wrists carry ~0.02 N·m, four steps of the motors' 12-bit torque code (4.9 mN·m), so
    quantisation alone costs a few mrad there (measured: 1–5 mrad mean, ≤ 12 mrad peak)."""
    result = emulated_run(tmp_path, duration=3.0, profile=profile)
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    missed = result.outcome.timing["missed"]
    assert len(log.k) == result.outcome.cycles and 1200 - missed <= len(log.k) <= 1200
    assert log.has_truth() and log.metadata["emulated"] == "true"
    err = np.abs(log.fields["q_des"] - log.fields["q_true"])
    assert np.all(err.max(axis=0) < 15e-3), err.max(axis=0)
    limit = np.array([float(x) for x in log.metadata["torque_limit"].split(",")])
    at_limit = np.mean(np.abs(log.fields["tau_applied"]) >= limit * 0.999, axis=0)
    assert np.all(at_limit < 0.01), at_limit
    # Timing per cycle, raw frames both ways, and the run's reply counts are all in the log.
    assert len(log.timing["lateness"]) == len(log.k) and np.all(np.isfinite(log.timing["read"]))
    dirs = {f["dir"] for f in frames(result.log_path)}
    assert dirs == {"tx", "rx"} and log.frames >= 12 * len(log.k)
    assert log.metadata["driver"] == {"canbus": "mit", "canbus-cia402": "cia402"}[profile]
    # The report of a CAN log has the loop's timing, from /hil/timing, matching the run's own summary.
    timing = analyse(log).to_json()["timing"]
    assert timing["cycles"] == len(log.k) and timing["missed"] <= missed  # a skip after the last cycle is not logged
    assert timing["max"] == pytest.approx(result.outcome.timing["max"])
    assert result.replies.success_rate > 0.98


def test_a_joint_that_stops_answering_stops_the_run_safely(tmp_path):
    """Joint 3 goes silent at 0.5 s: the run stops on the third cycle without its reply
    (max_stale_cycles = 3), the fault is in the log, and every motor got its disable frame."""
    result = emulated_run(tmp_path, "emulator.faults.silent={3: 0.5}")
    assert result.outcome.fault and "no feedback from joint 3" in result.outcome.reason
    log = read_log(result.log_path)
    assert [e["kind"] for e in log.events][:3] == ["start", "fault", "stop"]
    rx3 = [f["t"] for f in frames(result.log_path) if f["dir"] == "rx" and f["id"] == 0x13]  # MST_ID 3
    last_reply, stopped = max(rx3), log.t[-1]
    # 3 stale cycles make the fault; the frames' and the cycles' clocks start a few ms apart and a busy
    # machine may skip a period, hence up to 8 periods between the last reply and the last cycle.
    assert stopped - last_reply <= 8 / 400
    disables = {f["id"] for f in frames(result.log_path) if f["dir"] == "tx" and bytes.fromhex(f["data"]) == DISABLE}
    assert disables == {1, 2, 3, 4, 5, 6}


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_a_motor_fault_flag_stops_the_run(tmp_path, profile):
    result = emulated_run(tmp_path, "emulator.faults.motor_fault={2: [0.5, overcurrent]}", profile=profile)
    assert result.outcome.fault and "joint 2 reports a motor fault" in result.outcome.reason
    log = read_log(result.log_path)
    fault = next(e for e in log.events if e["kind"] == "fault")
    assert "joint 2" in fault["reason"] and log.t[-1] < 0.6


def test_a_silent_drive_stops_a_cia402_run(tmp_path):
    result = emulated_run(tmp_path, "emulator.faults.silent={5: 0.5}", profile="canbus-cia402")
    assert result.outcome.fault and "no feedback from joint 5" in result.outcome.reason
    assert read_log(result.log_path).t[-1] < 0.5 + 5 / 400


def test_late_replies_are_counted_not_used_as_fresh(tmp_path):
    """Replies held back by 1.5 ms from 0.5 s arrive after the cycle's 1.9 ms deadline: the cycle counts
    them missing, the next exchange discards them as late instead of taking them for fresh feedback.
    (A reply late by more than a whole period cannot be told from a fresh one: neither MIT nor a CiA 402
    TPDO without a SYNC counter carries a sequence number.)"""
    result = emulated_run(tmp_path, "emulator.faults.late_from_s=0.5", "emulator.faults.late_s=0.0015",
                          "safety.max_stale_cycles=1000", "safety.max_tracking_error=1.0",
                          "safety.max_consecutive_overruns=100000")
    counts = result.replies
    # The loop waits out the deadline every cycle from 0.5 s on (and may overrun, hence the high
    # overrun limit): hundreds of replies are counted missing, then discarded as late when they turn up.
    assert counts.missing > 300 and counts.late > 50, counts


def test_a_rate_the_bus_cannot_carry_is_refused_with_what_would_fit(tmp_path):
    with pytest.raises(ProfileError) as err:
        Experiment(load_profile("canbus", [f"log.dir={tmp_path}", "rate_hz=1000"]), "e-e-nftsmc", emulate=True)
    msg = str(err.value)
    assert "--set rate_hz=1000" in msg and "162%" in msg and "at most 494 Hz" in msg
    assert not list(tmp_path.glob("*.mcap"))


def test_an_unknown_driver_lists_the_known_ones(tmp_path):
    proc = subprocess.run([str(HILCTL), "run", "-p", "canbus", "--emulate", "--yes", "--set", "driver.name=nope",
                           "--set", f"log.dir={tmp_path}"], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown driver 'nope'" in proc.stderr and "mit" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_ctrl_c_mid_run_disables_the_motors_and_closes_the_log(tmp_path):
    proc = subprocess.Popen([str(HILCTL), "run", "-p", "canbus", "--emulate", "--yes", "--duration", "30",
                             "--set", f"log.dir={tmp_path}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not list(tmp_path.glob("*.mcap")) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 130 and "Traceback" not in err
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and 0 < len(log.k) < 12_000
    assert "interrupted" in next(e for e in log.events if e["kind"] == "stop")["reason"]
    tail = frames(path)[-60:]
    disables = {f["id"] for f in tail if f["dir"] == "tx" and bytes.fromhex(f["data"]) == DISABLE}
    assert disables == {1, 2, 3, 4, 5, 6}


def test_a_real_bus_needs_a_can_capable_kernel_or_says_why(tmp_path):
    """Off the virtual bus (here socketcan on a kernel without AF_CAN) the error is one clear line."""
    if can_interfaces_available():
        pytest.skip("this kernel has CAN: the socketcan path is covered by tests/test_vcan.py")
    proc = subprocess.run([str(HILCTL), "run", "-p", "canbus", "--yes", "--interface", "socketcan", "--channel",
                           "vcan0", "--set", f"log.dir={tmp_path}"], capture_output=True, text=True)
    assert proc.returncode == 2 and "no CAN support" in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.mcap"))


def test_a_listener_that_raises_never_kills_reception():
    import can

    from hilctl.plants.can import CanTransport

    host = can.Bus(interface="virtual", channel="listener-test", ignore_config=True)
    other = can.Bus(interface="virtual", channel="listener-test", ignore_config=True)
    transport = CanTransport(host)
    try:
        def explode(msg):
            raise RuntimeError("a buggy listener")

        transport._listeners.insert(0, explode)
        for i in range(5):
            other.send(can.Message(arbitration_id=0x100 + i, data=b"\x01", is_extended_id=False))
        got = []
        deadline = time.monotonic() + 2
        while len(got) < 5 and time.monotonic() < deadline:
            try:
                got.append(transport._rx.get(timeout=0.1).arbitration_id)
            except Exception:  # noqa: BLE001 - queue.Empty: keep waiting until the deadline
                pass
        assert got == [0x100, 0x101, 0x102, 0x103, 0x104]
    finally:
        transport.close()
        other.shutdown()


class _FlakyBus:
    """A bus whose transmit queue is full for the first `full` sends (ENOBUFS / buffer full)."""

    def __init__(self, full: int):
        self.full, self.sent = full, []

    def send(self, msg, timeout=None):
        import can

        if self.full:
            self.full -= 1
            raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")
        self.sent.append(msg)


def test_a_full_transmit_queue_is_retried_with_bounded_back_off():
    import can

    from hilctl.plants.can import SEND_RETRIES, BusError, CanTransport, ReplyCounts

    transport = CanTransport.__new__(CanTransport)  # the send path only: no bus reader thread
    transport.sink, transport.counts = None, ReplyCounts()
    transport.bus = _FlakyBus(full=2)
    msg = can.Message(arbitration_id=1, data=b"\x00" * 8, is_extended_id=False)
    transport.send([msg])
    assert transport.bus.sent == [msg] and transport.counts.send_retries == 2
    transport.bus = _FlakyBus(full=100)
    started = time.monotonic()
    with pytest.raises(BusError, match="retries"):
        transport.send([msg])
    assert time.monotonic() - started < 0.1 and transport.counts.send_retries == 2 + SEND_RETRIES
