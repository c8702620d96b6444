"""CAN FD: the frame-time formula against frame times computed by hand, the bus check, FD frames on the
bus and in the log, the emulated arm answering in FD (in lockstep, and in its own process over hilctl's
Unix-socket interface), and a motor configured for the other format named, not waited out."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import can
import numpy as np
import pytest
from cli_calls import hilctl, invoke, one_error_line, start
from hypothesis import given, settings
from hypothesis import strategies as st
from test_can import WALL_CLOCK, disabled_ids, frames, run

from hilctl.driver import fd_frame_bits
from hilctl.errors import ProfileError
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.plants.can import fd_frame_time_s
from hilctl.profile import load_profile
from hilctl.unixcan import UnixCanBus, UnixCanServerBus, _matcher, decode, encode

US = 1e-6

# Hand-computed worst-case frame times, ISO CAN FD base format (11-bit ID), intermission included.
#   nominal rate: SOF 1 + ID 11 + RRS 1 + IDE 1 + FDF 1 + res 1 + BRS 1 = 17, + CRC delimiter 1 + ACK 1
#                 + ACK delimiter 1 + EOF 7 + IFS 3 = 13, + 4 dynamic stuff bits of the 17 (one per 4
#                 after the first: after bits 5, 9, 13, 17) = 34 bits whatever the length
#   data rate:    ESI 1 + DLC 4 + 8n + stuff count 4 + CRC (17, or 21 above 16 bytes) + fixed stuff
#                 bits (6, or 7) + the rest of the dynamic stuff bits: ⌊(22 + 8n − 1)/4⌋ − 4
HAND = [
    # (bytes, nominal, data rate, BRS, µs, how)
    (8, 1e6, 5e6, True, 56.6, "34 µs + (1+4+64+4+17+6 = 96, + ⌊85/4⌋−4 = 17) 113 bits / 5 M = 22.6 µs"),
    (0, 1e6, 5e6, True, 40.6, "34 µs + (1+4+4+17+6 = 32, + ⌊21/4⌋−4 = 1) 33 bits / 5 M = 6.6 µs"),
    (12, 1e6, 5e6, True, 64.6, "34 µs + (1+4+96+4+17+6 = 128, + ⌊117/4⌋−4 = 25) 153 bits / 5 M = 30.6 µs"),
    (20, 1e6, 5e6, True, 81.6, "34 µs + (1+4+160+4+21+7 = 197, + ⌊181/4⌋−4 = 41) 238 bits / 5 M = 47.6 µs"),
    (64, 1e6, 5e6, True, 169.6, "34 µs + (1+4+512+4+21+7 = 549, + ⌊533/4⌋−4 = 129) 678 bits / 5 M = 135.6 µs"),
    (8, 5e5, 2e6, True, 124.5, "34 bits / 500 k = 68 µs + 113 bits / 2 M = 56.5 µs"),
    (8, 1e6, 5e6, False, 147.0, "no bit-rate switch: 34 + 113 = 147 bits at 1 M"),
]


@pytest.mark.parametrize("n, nominal, data, brs, us, how", HAND,
                         ids=[f"{h[0]}B-{h[1]:g}-{h[2]:g}-{h[3]}" for h in HAND])
def test_fd_frame_times_match_the_hand_computed_ones(n, nominal, data, brs, us, how):
    assert fd_frame_time_s(n, nominal, data, brs) == pytest.approx(us * US, rel=1e-12), how


def test_fd_frame_bits_without_stuffing_and_the_lengths_fd_has():
    # No stuffing: 30 nominal bits; 8 bytes: 96 data bits (49.2 µs at 1 / 5 Mbit/s); 64 bytes: 549
    assert fd_frame_bits(8, worst_case=False) == (30, 96) and fd_frame_bits(64, worst_case=False) == (30, 549)
    for bad in (9, 13, 65, -1):
        with pytest.raises(ValueError, match="CAN FD carries"):
            fd_frame_bits(bad)


def test_the_bus_check_for_six_joints_on_fd():
    """12 frames of 8 bytes, 679.2 µs a cycle worst case: 1 kHz is 68 % of the bus, and 80 % allows
    ⌊0.8 / 679.2 µs⌋ = 1177 Hz (classic CAN at 1 Mbit/s: 493 Hz)."""
    lp = load_profile("canbus-fd", [])
    exp = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    assert exp.bus_load == pytest.approx(12 * 56.6e-6 * 1000)
    with pytest.raises(ProfileError) as err:
        Experiment(load_profile("canbus-fd", ["rate_hz=1200"]), "e-e-nftsmc", emulate="lockstep")
    msg = str(err.value)
    assert "--set rate_hz=1200" in msg and "82%" in msg and "at most 1177 Hz fits" in msg, msg
    assert "CAN FD bus at 1 Mbit/s nominal, 5 Mbit/s data" in msg and "679.2 µs" in msg, msg
    assert math.floor(0.8 / (12 * 56.6e-6)) == 1177


@pytest.mark.parametrize("override, words", [
    (["bus.data_bitrate=null"], ["--set bus.data_bitrate=null", "missing"]),
    (["bus.data_bitrate=500000"], ["--set bus.data_bitrate=500000", "below the nominal bus.bitrate 1000000"]),
])
def test_an_fd_bus_without_a_sound_data_rate_is_refused(tmp_path, override, words):
    set_args = [a for s in override for a in ("--set", s)]
    one_error_line(invoke("run", "-p", "canbus-fd", "--emulate", "--yes", *set_args, "--set", f"log.dir={tmp_path}"),
                   *words)
    assert not list(tmp_path.glob("*.mcap"))


def test_fd_without_bit_rate_switching_counts_everything_at_the_nominal_rate():
    lp = load_profile("canbus-fd", ["bus.bitrate_switch=false", "rate_hz=400", "bus.reply_timeout_s=null"])
    exp = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    assert exp.bus_load == pytest.approx(12 * 147e-6 * 400)


def test_the_arm_runs_at_1_khz_on_fd_in_lockstep(tmp_path):
    """canbus-fd for 1 s in lockstep: 1000 cycles, every reply on time and in time, every frame on the
    bus an FD frame with the bit-rate switch, both ways, the payloads the classic 8 bytes."""
    result = run(tmp_path, duration=1.0, profile="canbus-fd")
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    assert result.outcome.cycles == len(log.k) == 1000
    c = result.replies
    assert c.expected == 6 * 999 and c.missing == c.late == c.malformed == 0  # the first cycle: bring-up's
    recorded = frames(result.log_path)
    assert {(f["dir"], f["fd"], f["brs"], f["dlc"]) for f in recorded} == {("tx", True, True, 8), ("rx", True, True, 8)}
    assert disabled_ids(result.log_path) == {1, 2, 3, 4, 5, 6}
    err = np.abs(log.fields["q_des"] - log.fields["q_true"])
    assert np.all(err.max(axis=0) < 15e-3), err.max(axis=0)


def test_classic_runs_record_classic_frames(tmp_path):
    result = run(tmp_path, duration=0.1)
    assert not result.outcome.fault, result.outcome.reason
    assert {(f["fd"], f["brs"]) for f in frames(result.log_path)} == {(False, False)}


# A motor whose bit-rate register already names the bus's rate but which still answers in the other format:
# a Damiao's new register 35 takes effect only after it is stored and the motor powered again. The register
# check (the configuration lock) passes; the frames themselves show the mismatch.
OTHER_FORMAT = {"canbus-fd": ("false", 9), "canbus": ("true", 4)}  # can_br 9: FD at 5 Mbit/s; 4: 1 Mbit/s


def other_format(profile: str) -> list[str]:
    fd, code = OTHER_FORMAT[profile]
    return [f"emulator.fd={fd}", f"emulator.motor_config.can_br={code}"]


@pytest.mark.parametrize("profile, words", [
    ("canbus-fd", "joint 1 answered in a classic CAN frame (ID 0x011) on a CAN FD bus (bus.fd: true)"),
    ("canbus", "joint 1 answered in a CAN FD frame (ID 0x011) on a classic bus (bus.fd: false)"),
])
def test_a_motor_configured_for_the_other_format_is_named_at_bring_up(tmp_path, profile, words):
    """In lockstep (no preflight): the run stops at bring-up, naming the joint and the mismatch, and every
    motor is disabled with its disable answered (the replies in the other format are still taken); the
    stepped clock shows no reply deadline was waited out."""
    lp = load_profile(profile, [f"log.dir={tmp_path}", *other_format(profile)])
    exp = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    result = exp.run()
    assert result.outcome.fault and result.outcome.cycles == 0 and words in result.outcome.reason, result.outcome
    assert disabled_ids(result.log_path) == {1, 2, 3, 4, 5, 6}
    assert not exp.session.served.arm._enabled.any()
    assert result.replies.missing == 0
    timeout = 0.25  # the driver's reply wait in bring-up and shut-down: not one of them ran out
    assert exp.time() < timeout, exp.time()


@pytest.mark.parametrize("profile, words", [
    ("canbus-fd", "answered in a classic CAN frame"),
    ("canbus", "answered in a CAN FD frame"),
])
def test_hilctl_run_names_the_mismatch_with_the_arm_in_its_own_process(tmp_path, profile, words):
    """The real command, the arm in its own process (over the Unix-socket interface): the preflight names
    the mismatch in one line, exit 2, nothing enabled, no log."""
    sets = [arg for s in other_format(profile) for arg in ("--set", s)]
    call = invoke("run", "-p", profile, "--emulate", "--yes", *sets, "--set", f"log.dir={tmp_path}")
    one_error_line(call, words, "Damiao: register 35")
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize("profile, emulator_fd, words", [
    ("canbus-fd", "false", "register 35 (can_br) is classic CAN at 1000000 bit/s (code 4): the profile's is a "
                           "CAN FD bus (bus.fd true, bus.data_bitrate 5000000)"),
    ("canbus", "true", "register 35 (can_br) is CAN FD at a data rate of 5000000 bit/s (code 9): the profile's "
                       "is a classic CAN bus (bus.fd false, bus.bitrate 1000000)"),
])
def test_a_motor_whose_bit_rate_register_names_the_other_format_is_refused(tmp_path, profile, emulator_fd, words):
    """The configuration lock reads register 35 before any enable frame: a motor set for the other format
    refuses the run (exit 1) in one line naming the joint, the register, its value and the profile's. In
    lockstep: on the wall clock a slow machine may see a late register reply first, in the other format,
    and refuse the run for that (also naming the joint; tests/test_vcan.py shows it)."""
    from hilctl.driver import MotorConfigMismatch

    lp = load_profile(profile, [f"emulator.fd={emulator_fd}", "bus.data_bitrate=5000000", f"log.dir={tmp_path}"])
    exp = Experiment(lp, "e-e-nftsmc", emulate="lockstep")
    session = exp.connect()
    with pytest.raises(MotorConfigMismatch) as info:
        session.preflight()
    exp.close()
    assert info.value.exit_code == 1 and "joint 1 (ESC_ID 0x001): " + words in str(info.value)
    assert "\n" not in str(info.value) and not list(tmp_path.glob("*.mcap"))


@pytest.mark.wallclock
def test_the_emulated_arm_answers_in_fd_from_its_own_process(tmp_path):
    """`--emulate` with an FD bus: the arm's process serves hilctl's Unix-socket interface (no vcan here),
    the run completes at WALL_CLOCK's rate with every frame FD both ways. The real-time figures at 1 kHz
    are bench/can_loop.py's."""
    result = run(tmp_path, *WALL_CLOCK, duration=1.0, profile="canbus-fd", emulate=True)
    assert not result.outcome.fault, result.outcome.reason
    log = read_log(result.log_path)
    assert "emulated arm, process" in log.metadata["bus"]
    # The socket is in a folder of the run's own (mode 0700, gone with the run), never the profile's
    # channel name taken as a path in the working directory.
    socket_path = re.search(r"hilctl-unix:(\S+)", log.metadata["bus"])[1]
    assert os.path.isabs(socket_path) and Path(socket_path).parent.name.startswith("hilctl-can-")
    assert not Path(socket_path).parent.exists()
    recorded = frames(result.log_path)
    assert {(f["dir"], f["fd"], f["brs"]) for f in recorded} == {("tx", True, True), ("rx", True, True)}
    assert result.replies.malformed == 0 and result.replies.received > 0


# --- hilctl's python-can interface over a Unix socket -----------------------------------------------------


def test_frames_cross_the_unix_socket_whole(tmp_path):
    """Through python-can's own Bus(interface="hilctl-unix") (the entry point): FD, bit-rate switch, ESI, an
    extended ID and 64 bytes survive; a batch arrives as one packet in order; what one client sends reaches
    the server and the other client, and what the server sends reaches both."""
    path = str(tmp_path / "bus")
    server = UnixCanServerBus(path)
    a = can.Bus(interface="hilctl-unix", channel=path)
    b = UnixCanBus(path)
    try:
        assert isinstance(a, UnixCanBus)
        fd = can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, is_fd=True, bitrate_switch=True,
                         error_state_indicator=True, data=bytes(range(64)))
        classic = can.Message(arbitration_id=0x11, is_extended_id=False, data=b"\x01\x02")
        a.send_batch([fd, classic])
        got = [server.recv(5.0), server.recv(5.0)]
        for bus in (server, b):
            if bus is b:
                got = [b.recv(5.0), b.recv(5.0)]
            assert got[0].arbitration_id == 0x1ABCDEF0 and got[0].is_extended_id and got[0].is_fd
            assert got[0].bitrate_switch and got[0].error_state_indicator and bytes(got[0].data) == bytes(range(64))
            assert got[1].arbitration_id == 0x11 and not got[1].is_fd and bytes(got[1].data) == b"\x01\x02"
        server.send(can.Message(arbitration_id=0x21, is_fd=True, data=bytes(8)))
        assert a.recv(0.0) is None  # queued until the flush, as the emulated arm's replies are
        server.flush_tx()
        for bus in (a, b):
            msg = bus.recv(5.0)
            assert msg.arbitration_id == 0x21 and msg.is_fd and not msg.bitrate_switch
    finally:
        a.shutdown()
        b.shutdown()
        server.shutdown()
    assert not (tmp_path / "bus").exists()


@settings(max_examples=300, deadline=None)
@given(filters=st.lists(st.fixed_dictionaries(
    {"can_id": st.integers(0, 0x3FFFFFFF), "can_mask": st.sampled_from([0x7FF, 0x1FFFFFFF, 0x7F0, 0, 0xFFFFFFFF])},
    optional={"extended": st.booleans()}), max_size=4),
    frames=st.lists(st.tuples(st.integers(0, 0x1FFFFFFF), st.booleans()), min_size=1, max_size=8))
def test_the_unix_sockets_filters_pass_what_python_cans_would(filters, frames):
    """UnixCanBus filters frames itself (a set lookup for a filter on one whole ID): the frames it passes
    are exactly those python-can's own check (BusABC._matches_filters) passes, whatever the filters."""
    msgs = [can.Message(arbitration_id=aid if ext else aid & 0x7FF, is_extended_id=ext) for aid, ext in frames]
    reference = can.BusABC.__new__(UnixCanBus)
    reference._filters = filters or None
    ours = _matcher(filters)
    assert [ours(m) for m in msgs] == [can.BusABC._matches_filters(reference, m) for m in msgs]


def test_a_filtered_unix_socket_bus_receives_only_what_its_filters_pass(tmp_path):
    path = str(tmp_path / "bus")
    server = UnixCanServerBus(path)
    client = UnixCanBus(path, can_filters=[{"can_id": 0x11, "can_mask": 0x7FF, "extended": False},
                                           {"can_id": 0x100, "can_mask": 0x700}])
    try:
        client.send(can.Message(arbitration_id=0x1, data=b""))  # the server accepts the client
        assert server.recv(5.0) is not None
        for aid, ext in [(0x11, True), (0x12, False), (0x11, False), (0x1FF, True), (0x255, False)]:
            server.send(can.Message(arbitration_id=aid, is_extended_id=ext, data=b""))
        server.flush_tx()
        got = [(m.arbitration_id, m.is_extended_id) for m in iter(lambda: client.recv(1.0), None)]
        assert got == [(0x11, False), (0x1FF, True)]
    finally:
        client.shutdown()
        server.shutdown()


def test_a_packet_that_is_not_this_protocol_yields_no_frames():
    packet = encode([can.Message(arbitration_id=1, data=bytes(8))])
    assert len(decode(packet, "x")) == 1
    assert decode(packet[:-1], "x") == [] and decode(packet[:5], "x") == []


def test_an_absent_socket_is_a_clear_bus_error(tmp_path):
    from hilctl.plants.can import BusError, open_bus

    with pytest.raises(BusError, match="cannot open CAN bus hilctl-unix:.*cannot connect"):
        open_bus("hilctl-unix", str(tmp_path / "none"), 1_000_000, fd=True)


def test_socketcand_refuses_fd():
    from hilctl.plants.can import BusError, open_bus

    with pytest.raises(BusError, match="classic frames only"):
        open_bus("socketcand", "can0", 1_000_000, fd=True, host="127.0.0.1", port=1)


@pytest.mark.wallclock
def test_hilctl_emulate_serves_fd_over_the_unix_socket_to_a_run_in_another_terminal(tmp_path):
    """`hilctl emulate --interface hilctl-unix --channel PATH` and `hilctl run --interface hilctl-unix` as
    two commands, canbus-fd at WALL_CLOCK's rate: the run passes the preflight, completes with every frame
    FD both ways, and the emulator stops cleanly on Ctrl-C, removing its socket."""
    import signal

    path = tmp_path / "bus"
    emulator = start("emulate", "-p", "canbus-fd", "--interface", "hilctl-unix", "--channel", path, cwd=tmp_path)
    try:
        banner = emulator.stdout.readline()  # printed once the arm answers
        assert f"on hilctl-unix:{path}" in banner, banner + emulator.stderr.read() if emulator.poll() else banner
        assert f"--interface hilctl-unix --channel {path}" in emulator.stdout.readline()
        logs = tmp_path / "logs"
        call = hilctl("run", "-p", "canbus-fd", "--interface", "hilctl-unix", "--channel", path, "--yes",
                      "--duration", "1", "--set", f"log.dir={logs}", *[a for s in WALL_CLOCK for a in ("--set", s)],
                      cwd=tmp_path, timeout=300)
        assert call.code == 0, call.err
        title = "".join(call.out.split())  # the table's title wraps a long path, even inside it
        assert f"preflight·hilctl-unix:{path}" in title and "Traceback" not in call.err
        (log,) = logs.glob("*.mcap")
        assert {(f["fd"], f["brs"]) for f in frames(log)} == {(True, True)}
    finally:
        emulator.send_signal(signal.SIGINT)
        out, err = emulator.communicate(timeout=30)
    assert emulator.returncode == 0 and "stopped; handled" in out and "Traceback" not in err, err
    assert not path.exists()


def test_the_bit_rate_register_codes_of_damiao_motors():
    """Register 35's codes (Damiao's table): 0-4 classic CAN at 125 k…1 Mbit/s, 5-11 CAN FD, the code
    naming the data phase's rate (9: 5 Mbit/s, the canbus-fd profile's)."""
    from hilctl_drivers.damiao import bitrate_mismatch

    assert bitrate_mismatch(4, 1_000_000) is None and bitrate_mismatch(0, 125_000) is None
    assert bitrate_mismatch(9, 5_000_000, fd=True) is None and bitrate_mismatch(11, 10_000_000, fd=True) is None
    assert "500000 bit/s (code 3), the profile's bus.bitrate is 1000000" in bitrate_mismatch(3, 1_000_000)
    assert "2000000 bit/s (code 5), the profile's bus.data_bitrate is 5000000" in bitrate_mismatch(5, 5_000_000, True)
    assert "classic CAN at 1000000" in bitrate_mismatch(4, 1_000_000, fd=True)
    assert "CAN FD at a data rate of 5000000" in bitrate_mismatch(9, 1_000_000)
    assert "code 12, no Damiao bit rate" in bitrate_mismatch(12, 1_000_000)
    assert bitrate_mismatch(3, None) is None  # the bus's rate unknown: nothing to compare
