"""The motors' own watchdogs and the motor-configuration lock: the Damiao register protocol by golden
frames, the lock refusing a motor that is not the profile's before any enable frame, the `motors`
record, the emulated motors honouring what the host sets (factory default: no watchdog), and a host
SIGKILLed mid-run whose motors are disabled by their own watchdogs (across processes on this machine;
over vcan0 in tests/test_vcan.py)."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import time

import numpy as np
import pytest
from cli_calls import ENV, HILCTL, check_contract, invoke, start, wait_for_log
from hilctl_drivers import damiao

from hilctl.driver import WATCHDOG_PERIODS, MotorConfigMismatch
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.profile import load_profile

PERIOD = 1 / 400  # the CAN profiles' rate


# --- the Damiao register protocol: golden frames ---------------------------------------------------------
# Worked out by hand from the layout [ESC_ID low, ESC_ID high, command, RID, d0..d3] on 0x7FF (reply on
# MST_ID with the same layout; values little-endian), the layout openarm_can's pack_query_param_data and
# parse_motor_param_data and damiao-motor's _send_register_cmd and decode_register_reply use too.

def test_golden_register_requests():
    # Read TIMEOUT (RID 9) of ESC_ID 0x001.
    assert bytes(damiao.read_request(0x001, 9).data) == bytes.fromhex("0100330900000000")
    # Write TIMEOUT = 1000 units (50 ms at 50 µs) to ESC_ID 0x001: 1000 = 0x000003E8, little-endian E8 03 00 00.
    assert bytes(damiao.write_request(0x001, 9, 1000).data) == bytes.fromhex("01005509e8030000")
    # Write VMAX (RID 22 = 0x16) = 8.0 to ESC_ID 0x003: float32 8.0 = 0x41000000, little-endian 00 00 00 41.
    assert bytes(damiao.write_request(0x003, 22, 8.0).data) == bytes.fromhex("0300551600000041")
    # Store to flash, ESC_ID 0x102 (an ID above 0xFF: its high byte is 0x01).
    assert bytes(damiao.store_request(0x102).data) == bytes.fromhex("0201aa0100000000")
    msg = damiao.read_request(0x001, 9)
    assert (msg.arbitration_id, msg.dlc, msg.is_extended_id) == (0x7FF, 8, False)


def test_golden_register_replies():
    # PMAX (RID 21 = 0x15) of ESC_ID 0x001 read as 12.5: float32 0x41480000.
    assert damiao.parse_reply(bytes.fromhex("0100331500004841")) == (0x001, 0x33, 21, 12.5)
    # can_br (RID 35 = 0x23) = 4, a uint32: 1 Mbit/s.
    assert damiao.parse_reply(bytes.fromhex("0400332304000000")) == (0x004, 0x33, 35, 4)
    # The echo of a TIMEOUT write.
    assert damiao.parse_reply(bytes.fromhex("01005509e8030000")) == (0x001, 0x55, 9, 1000)
    # A status reply (ERR|ID, pos, vel, tau, temperatures) is no register reply.
    assert damiao.parse_reply(bytes.fromhex("118a3d7ff80c1e20")) is None


def test_timeout_units_round_up_and_the_bit_rate_codes():
    assert damiao.timeout_units(0.05) == 1000 and damiao.timeout_units(0.0625) == 1250
    assert damiao.timeout_units(60e-6) == 2  # never shorter than asked
    assert damiao.bitrate_mismatch(4, 1_000_000) is None
    assert "500000 bit/s (code 3)" in damiao.bitrate_mismatch(3, 1_000_000)
    assert "code 9" in damiao.bitrate_mismatch(9, 1_000_000)


# --- the lock, the record, the watchdog in lockstep ------------------------------------------------------

def lockstep(tmp_path, *overrides, profile="canbus", duration=0.2):
    lp = load_profile(profile, [f"log.dir={tmp_path}", f"duration_s={duration}", *overrides])
    return Experiment(lp, "e-e-nftsmc", emulate="lockstep")


@pytest.mark.parametrize("override, register, motor, profile", [
    ("emulator.motor_config.v_max=[8,8,8,30,30,10]", "joint 6 (ESC_ID 0x006): register 22 (VMAX)", "10", "30"),
    ("emulator.motor_config.ctrl_mode=2", "joint 1 (ESC_ID 0x001): register 10 (CTRL_MODE)", "2 (POS_VEL)", "(1)"),
    ("emulator.motor_config.can_bitrate=500000", "joint 1 (ESC_ID 0x001): register 35 (can_br)", "500000 bit/s",
     "1000000"),
])
def test_a_motor_not_as_the_profile_says_refuses_the_run_before_any_enable(tmp_path, override, register, motor,
                                                                            profile):
    """The preflight reads each motor's configuration: a difference is one line naming the joint, the
    register, the motor's value and the profile's; no joint was ever enabled, no log was written."""
    exp = lockstep(tmp_path, override)
    session = exp.connect()
    said: list[str] = []
    session.arm.listeners.append(said.append)
    with pytest.raises(MotorConfigMismatch) as info:
        session.preflight()
    exp.close()
    text = str(info.value)
    assert register in text and motor in text and profile in text and "\n" not in text
    assert not [s for s in said if "enabled" in s] and not list(tmp_path.glob("*.mcap"))


def test_a_motor_answering_on_another_mst_id_is_named(tmp_path):
    """A motor whose MST_ID is not the profile's answers where the host does not listen: the preflight shows
    it silent (so the run is refused), its row names the joint and where to look."""
    exp = lockstep(tmp_path, "emulator.motor_config.mst_id=[0x11,0x12,0x13,0x14,0x15,0x17]")
    session = exp.connect()
    rows = session.preflight()
    exp.close()
    assert [r.answered for r in rows] == [True] * 5 + [False]
    assert "joint 6 (ESC_ID 0x006)" in rows[5].fault and "driver.params.reply_ids" in rows[5].fault
    assert "joint 5 " not in rows[5].fault and all(r.fault is None for r in rows[:5])


def test_the_cli_refuses_a_mismatch_with_exit_1_and_one_line(tmp_path):
    call = invoke("run", "-p", "canbus", "--emulate", "--interface", "virtual", "--yes", "--duration", "0.2",
                  "--set", f"log.dir={tmp_path}", "--set", "emulator.motor_config.t_max=[28,28,28,10,10,12]")
    check_contract(call)
    assert call.code == 1, call
    assert "joint 6 (ESC_ID 0x006): register 23 (TMAX) is 12 on the motor, the profile's driver.params.t_max is 10" \
        in call.err_lines[-1]


def test_bring_up_sets_each_motors_watchdog_and_logs_the_configuration(tmp_path):
    """Factory default: no watchdog. After the run's bring-up every emulated motor holds the TIMEOUT the
    host wrote (25 periods by default), and the log's `motors` record says what each motor reported."""
    exp = lockstep(tmp_path)
    session = exp.connect()
    assert np.all(np.isinf(session.arm.watchdog_s))
    result = exp.run()
    assert not result.outcome.fault, result.outcome.reason
    timeout = damiao.timeout_units(WATCHDOG_PERIODS * PERIOD) * damiao.TIMEOUT_UNIT_S
    assert np.allclose(session.arm.watchdog_s, timeout) and session.arm.watchdog_trips == 0
    joints = json.loads(read_log(result.log_path).records["motors"]["joints"])
    assert [j["index"] for j in joints] == [1, 2, 3, 4, 5, 6]
    config = [j["config"] for j in joints]
    assert [c["v_max"] for c in config] == [8.0, 8.0, 8.0, 30.0, 30.0, 30.0]
    assert [c["esc_id"] for c in config] == [1, 2, 3, 4, 5, 6]
    assert [c["mst_id"] for c in config] == list(range(0x11, 0x17))
    assert all(c["ctrl_mode"] == 1 and c["can_bitrate"] == 1_000_000 for c in config)
    assert all(c["timeout_s"] == pytest.approx(timeout) for c in config)


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_a_host_that_goes_silent_is_stopped_by_the_motors_own_watchdogs(tmp_path, profile):
    """Lockstep: bring-up, then nothing more from the host, as after a SIGKILL (CiA 402: its heartbeat
    stops too). Each motor disables itself at the first physics step past its watchdog: after at least
    the timeout, at most one physics step more."""
    exp = lockstep(tmp_path, "driver.params.watchdog_s=0.05", profile=profile)
    session = exp.connect()
    session.plant.start()
    arm, dt = session.arm, session.arm.plant.dt
    assert all(arm.enabled(j) for j in range(6)) and np.allclose(arm.watchdog_s, 0.05)
    heartbeat = getattr(session.host, "_heartbeat", None)
    if heartbeat is not None:
        heartbeat.stop()  # the process is gone, and with it the heartbeat the drives watch
    for _ in range(round((0.05 + 3 * dt) / PERIOD) + 1):  # the stepped time moves a control period at a time
        exp.time.advance_to(exp.time() + PERIOD)
    assert not any(arm.enabled(j) for j in range(6))
    assert sorted(t.joint for t in arm.trips) == list(range(6))
    for trip in arm.trips:
        assert trip.timeout_s == pytest.approx(0.05) and 0.05 < trip.silence_s <= 0.05 + dt + 1e-9
    if profile == "canbus-cia402":  # each drive did what 0x6007 says: a quick stop
        assert {session.served.server.device.state(j) for j in range(6)} <= {"QUICK STOP ACTIVE", "FAULT"}
    exp.close()


def test_cia402_bring_up_sets_each_drives_heartbeat_consumer_and_logs_the_configuration(tmp_path):
    """Factory default: no consumer (0x1016 = 0). After bring-up each drive watches the host's heartbeat
    (node 127) for 25 periods and quick-stops on its loss (0x6007 = 3), as the `motors` record says."""
    exp = lockstep(tmp_path, profile="canbus-cia402")
    session = exp.connect()
    assert np.all(np.isinf(session.arm.watchdog_s))
    result = exp.run()
    assert not result.outcome.fault, result.outcome.reason
    ms = np.ceil(WATCHDOG_PERIODS * PERIOD * 1000)
    assert np.allclose(session.arm.watchdog_s, ms / 1000) and session.arm.watchdog_trips == 0
    config = [j["config"] for j in json.loads(read_log(result.log_path).records["motors"]["joints"])]
    assert [c["rated_torque_mNm"] for c in config] == [10000, 10000, 10000, 2000, 2000, 2000]
    assert all(c["timeout_s"] == ms / 1000 and c["heartbeat_from_node"] == 127 and c["abort_connection_option"] == 3
               for c in config)


def test_classic_firmware_says_it_has_no_watchdog(tmp_path):
    exp = lockstep(tmp_path, "driver.params={variant: classic, command_ids: [1, 2, 3, 4, 5, 6], p_max: 12.5, "
                             "v_max: 30, t_max: 10}")
    session = exp.connect()
    rows = session.preflight()
    assert all("no CAN-timeout register" in r.config["watchdog"] for r in rows)
    exp.close()


# --- SIGKILL across processes on this machine ------------------------------------------------------------

class Emulate:
    """`hilctl emulate` on a socketcand port of its own, in a process the host's death does not touch."""

    def __init__(self, profile: str):
        self.proc = subprocess.Popen([str(HILCTL), "emulate", "-p", profile, "--port", "0"], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env={**ENV, "PYTHONUNBUFFERED": "1"})
        self.output = ""
        found = self.wait_for(r"--set bus\.port=(\d+)", 1)
        self.port = int(found[0])

    def wait_for(self, pattern: str, count: int, timeout: float = 300) -> list[str]:
        """Read the output (unbuffered: a line left in a reader's buffer would never wake select) until
        `pattern` has matched `count` times."""
        deadline, fd = time.monotonic() + timeout, self.proc.stdout.fileno()
        while len(re.findall(pattern, self.output)) < count:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(fd, 65536).decode() if ready else ""
            if not chunk:
                self.proc.kill()
                raise AssertionError(f"emulator: {len(re.findall(pattern, self.output))} of {count} "
                                     f"{pattern!r}\n{self.output}{self.proc.communicate()[1]}")
            self.output += chunk
        return re.findall(pattern, self.output)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=60)
        self.output += out or ""
        assert self.proc.returncode == 0 and "Traceback" not in err, err


WATCHDOG_LINE = (r"joint (\d): disabled by its own watchdog ([\d.]+) ms after it last heard the host "
                 r"\(timeout ([\d.]+) ms\)")


@pytest.mark.wallclock
@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_a_sigkilled_host_leaves_every_motor_to_its_own_watchdog(tmp_path, profile):
    """`hilctl emulate` and `hilctl run` in two processes over socketcand on 127.0.0.1; the run is
    SIGKILLed once its loop runs (no stop sequence, no disable frame). The emulator's output after the kill
    shows every joint disabled by its own watchdog, never before the timeout the run set (0.2 s). The run
    is slow and patient (50 Hz, 25 silent cycles before a fault) so that a busy machine does not end it
    before the kill."""
    emulator = Emulate(profile)
    try:
        sets = ["rate_hz=50", "bus.reply_timeout_s=null", "safety.max_stale_cycles=25", "driver.params.watchdog_s=0.2",
                f"bus.port={emulator.port}", f"log.dir={tmp_path}"]
        run = start("run", "-p", profile, "--interface", "socketcand", "--yes", "--duration", "60",
                    *[a for s in sets for a in ("--set", s)], cwd=tmp_path)
        emulator.wait_for(r"joint \d: enabled", 6)
        wait_for_log(run, tmp_path, min_bytes=20_000)  # the loop runs: its log holds cycles
        before_kill = len(re.findall(WATCHDOG_LINE, emulator.output))
        run.send_signal(signal.SIGKILL)
        run.communicate(timeout=60)
        trips = emulator.wait_for(WATCHDOG_LINE, before_kill + 6, timeout=120)[before_kill:]
        emulator.stop()
    finally:
        if emulator.proc.poll() is None:
            emulator.proc.kill()
    assert sorted(int(j) for j, _, _ in trips) == [1, 2, 3, 4, 5, 6]
    assert all(float(timeout) == pytest.approx(200.0) and float(silence) >= float(timeout)
               for _, silence, timeout in trips), trips
    print(f"{profile}: watchdog trips after SIGKILL (ms): {[float(s) for _, s, _ in trips]}")


# --- the current Mini Cheetah firmware's 7-byte reply -----------------------------------------------------

def test_golden_seven_byte_reply_carries_the_bus_voltage():
    """`01 80 00 80 07 FF` is the 6-byte golden reply (P ±12.5, V ±65, T ±18: +0.00019 rad, +0.0159 rad/s,
    −0.0044 Nm); the current firmware adds the bus voltage in 8 bits over 0–40 V: 0x99 = 153 → 24.0 V."""
    from hilctl_drivers.mit import Ranges, pack_reply, unpack_reply

    ranges = Ranges(12.5, 65.0, 18.0)
    reply = unpack_reply(bytes.fromhex("01800080 07ff99".replace(" ", "")), ranges, "classic")
    assert reply.motor_id == 1 and reply.code == 0 and reply.temperatures == ()
    assert (reply.p, reply.v, reply.tau) == pytest.approx((0.00019, 0.0159, -0.0044), abs=1e-4)
    assert reply.bus_voltage == pytest.approx(24.0)
    assert pack_reply(1, reply.p, reply.v, reply.tau, ranges, "classic", dlc=7, bus_voltage=24.0)[6] == 0x99


def test_a_run_on_seven_byte_replies_logs_the_bus_voltage(tmp_path):
    exp = lockstep(tmp_path, "driver.params={variant: classic, command_ids: [1, 2, 3, 4, 5, 6], p_max: 12.5, "
                             "v_max: 30, t_max: 10, reply_dlc: 7}")
    result = exp.run()
    assert not result.outcome.fault, result.outcome.reason
    (event,) = [e for e in read_log(result.log_path).events if e["reason"] == "bus voltage"]
    assert event["detail"].count("24.0–24.0 V") == 6, event


def test_received_frames_carry_the_interfaces_receive_timestamp(tmp_path):
    """On a bus whose interface stamps what it receives (python-can's virtual bus here; SocketCAN gives the
    kernel's), /can/frames keeps that stamp beside the read time, for received frames only."""
    import mcap.reader
    import orjson

    lp = load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=0.1", "rate_hz=100", "bus.reply_timeout_s=null",
                                 "safety.max_stale_cycles=10"])
    result = Experiment(lp, "e-e-nftsmc", emulate="thread").run()
    with open(result.log_path, "rb") as f:
        frames = [orjson.loads(m.data) for _, _, m in mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"])]
    rx = [f for f in frames if f["dir"] == "rx"]
    assert rx and all(f["rx_timestamp"] > 1e9 for f in rx)  # epoch seconds
    assert not [f for f in frames if f["dir"] == "tx" and "rx_timestamp" in f]


# --- hilctl motors --------------------------------------------------------------------------------------

def test_motors_shows_each_joints_configuration_and_its_differences(tmp_path):
    """`hilctl motors --emulate --json -`: one object per joint with the motor's configuration and its
    differences from the profile; a difference is exit 1, and nothing was enabled."""
    call = invoke("motors", "-p", "canbus", "--emulate", "--interface", "virtual", "--json", "-",
                  "--set", "emulator.motor_config.v_max=[8,8,8,30,30,10]")
    assert call.code == 1 and "Traceback" not in call.err, call
    joints = json.loads(call.out)["joints"]
    assert [j["index"] for j in joints] == [1, 2, 3, 4, 5, 6]
    assert [j["config"]["v_max"] for j in joints] == [8.0, 8.0, 8.0, 30.0, 30.0, 10.0]
    assert [bool(j["mismatches"]) for j in joints] == [False] * 5 + [True]
    assert "register 22 (VMAX) is 10 on the motor" in joints[5]["mismatches"][0]
    call = invoke("motors", "-p", "canbus-cia402", "--emulate", "--interface", "virtual")
    assert call.code == 0 and "rated_torque_mNm 10000" in call.out and "none" in call.out, call


def test_motors_persist_stores_the_damiao_registers_once_and_refuses_a_mismatch(tmp_path):
    from hilctl.bringup import read_motors

    exp = lockstep(tmp_path)
    session = exp.connect()
    session.host.configure(session.transport)
    assert session.served.server.device.bank.stores == 0  # a run never writes flash
    session.host.persist(session.transport)
    assert session.served.server.device.bank.stores == 6  # one store (0xAA) per motor
    exp.close()
    lp = load_profile("canbus", ["emulator.motor_config.ctrl_mode=3"])
    with pytest.raises(Exception, match="not storing a configuration that differs from the profile"):
        read_motors(lp, True, "virtual", None, persist=True)


# --- hilctl zero, hilctl monitor ------------------------------------------------------------------------------

def test_zero_makes_the_current_pose_zero_and_is_refused_with_torque_on(tmp_path):
    """Lockstep: joint 2 stands at 0.7 rad; zeroing it (the set-zero frame) makes it read 0, the others keep
    their reading. Once torque is on, zeroing is refused and nothing moves."""
    from hilctl.bringup import zero_joints

    exp = lockstep(tmp_path)
    session = exp.connect()
    session.arm.plant.q[1] = 0.7
    before = session.host.probe(session.transport)
    assert before[1].q == pytest.approx(0.7, abs=1e-3)
    assert zero_joints(session, [1]) == {"joints": [2], "offset": None}
    after = session.host.probe(session.transport)
    assert after[1].q == pytest.approx(0.0, abs=1e-3)
    assert [after[j].q for j in (0, 2, 3, 4, 5)] == pytest.approx([before[j].q for j in (0, 2, 3, 4, 5)], abs=1e-3)
    session.plant.start()  # torque on (zero command)
    with pytest.raises(Exception, match=r"joint\(s\) \[1, 2, 3, 4, 5, 6\] have torque on"):
        zero_joints(session, list(range(6)))
    exp.close()


def test_zero_on_cia402_gives_the_profile_offset_that_reads_zero(tmp_path):
    from hilctl.bringup import zero_joints

    exp = lockstep(tmp_path, profile="canbus-cia402")
    session = exp.connect()
    session.arm.plant.q[3] = -0.4
    done = zero_joints(session, [3])
    assert done["joints"] == [4] and done["offset"][3] == pytest.approx(0.4, abs=1e-4)
    assert done["offset"][:3] == [0.0, 0.0, 0.0]
    exp.close()


def test_zero_and_monitor_through_the_cli():
    call = invoke("zero", "-p", "canbus", "--emulate", "--interface", "virtual", "--joint", "7", "--yes")
    check_contract(call)
    assert call.code == 2 and "joint 7 does not exist" in call.err_lines[-1]
    call = invoke("zero", "-p", "canbus", "--emulate", "--interface", "virtual", "--joint", "2,3", "--yes")
    assert call.code == 0 and "zeroed joint(s) [2, 3]" in call.out, call
    call = invoke("monitor", "-p", "canbus", "--emulate", "--interface", "virtual", "--duration", "0.2")
    assert call.code == 0 and "torque off" in call.out and "6 wrist_3_joint" in call.out, call


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_monitor_log_holds_every_reading(tmp_path, profile):
    """`monitor --log`: every reading goes to /monitor/joints of an MCAP log whose path is the last line,
    with the emulated arm's pose (hanging at the profile's start pose, torque off), a silent joint as null,
    and a start and a stop event; `report` reads the log (no cycles: nothing was run)."""
    import mcap.reader
    import orjson

    q0 = [0.0, -1.2, 1.4, -0.3, 0.5, 0.2]
    call = invoke("monitor", "-p", profile, "--emulate", "--interface", "virtual", "--duration", "1.0", "--log",
                  "--set", f"log.dir={tmp_path}", "--set", f"plant.q0={q0}", "--set", "emulator.faults.silent={3: 0}",
                  cwd=tmp_path)
    check_contract(call)
    assert call.code == 0, call
    (path,) = tmp_path.glob(f"*-{profile}-monitor.mcap")
    assert call.out.splitlines()[-1] == f"log: {path}"
    with open(path, "rb") as f:
        reader = mcap.reader.make_reader(f)
        samples = [orjson.loads(m.data) for _, _, m in reader.iter_messages(topics=["/monitor/joints"])]
        schemas = {c.topic: s.name for s, c, _ in reader.iter_messages(topics=["/monitor/joints"])}
    assert schemas == {"/monitor/joints": "hilctl.MonitorSample"}
    assert len(samples) >= 2 and all(b["t"] > a["t"] for a, b in zip(samples, samples[1:], strict=False))
    for sample in samples:
        assert sample["q"][2] is None and sample["status"][2] is None
        known = [j for j in range(6) if j != 2]
        # Torque off, the arm starts at q0 and sags under gravity only slowly in half a second.
        assert np.allclose([sample["q"][j] for j in known], [q0[j] for j in known], atol=0.05), sample["q"]
    log = read_log(path)
    assert log.complete and len(log.k) == 0 and log.metadata["controller"] == "monitor"
    assert [(e["kind"], e["reason"]) for e in log.events] == [("start", "monitor started"), ("stop", "completed")]
    report = invoke("report", str(path), cwd=tmp_path)
    assert report.code == 0, report


# --- CiA 402: the statusword before any controlword ----------------------------------------------------------

def test_a_drive_found_switched_on_is_not_stepped_back_and_ready_means_after_the_command(tmp_path):
    """Drive 1 is found SWITCHED ON (by the statusword read before any controlword): its first controlword
    holds it there (0x07), it never gets the blind shutdown (0x06) and it goes on to OPERATION ENABLED;
    every drive is reported ready only from a reply to an exchange that already carried 0x0F."""
    from hilctl_drivers.cia402.protocol import SWITCHED_ON

    exp = lockstep(tmp_path, profile="canbus-cia402")
    session = exp.connect()
    device = session.served.server.device
    device._drives[0].state = SWITCHED_ON  # as a previous session left it
    sent: list = []
    session.transport.sink = lambda t, d, m: sent.append(m) if d == "tx" else None
    session.plant.start()
    controlwords = [int.from_bytes(bytes(m.data[:2]), "little") for m in sent if m.arbitration_id == 0x201]
    assert controlwords[0] == 0x07 and 0x06 not in controlwords[:controlwords.index(0x0F)]
    assert {device.state(j) for j in range(6)} == {"OPERATION ENABLED"}
    for node in range(1, 7):  # 0x0F went out at least twice: the reply that said ready answered the second
        words = [int.from_bytes(bytes(m.data[:2]), "little") for m in sent if m.arbitration_id == 0x200 + node]
        assert words.count(0x0F) >= 2, (node, words)
    exp.close()
