"""MIT-mode driver: golden frames from the reference (docs §1.7), clamping, decoding and its errors,
parameter validation, bus arithmetic, and host + emulated device together through scripted fakes.
Offline: no CAN bus is opened."""

from __future__ import annotations

import can
import numpy as np
import pytest
from hilctl_drivers import mit
from hilctl_drivers.mit import (
    DM_J4310,
    Ranges,
    float_to_uint,
    pack_command,
    pack_reply,
    uint_to_float,
    unpack_command,
    unpack_reply,
)

from hilctl.driver import DecodeError, Device, Driver, DriverError, JointState, load
from hilctl.errors import SafetyFault

N = 6
CMD_IDS = [0x01, 0x02, 0x03, 0x04, 0x05, 0x06]
MST_IDS = [0x11, 0x12, 0x13, 0x14, 0x15, 0x16]
T_LSB = 20 / 4095  # DM-J4310 torque resolution


def damiao_params(**over) -> dict:
    params = {"variant": "damiao", "command_ids": CMD_IDS, "reply_ids": MST_IDS,
              "p_max": 12.5, "v_max": 30.0, "t_max": 10.0}
    params.update(over)
    return params


def classic_params(**over) -> dict:
    params = {"variant": "classic", "command_ids": CMD_IDS, "p_max": 12.5, "v_max": 65.0, "t_max": 18.0}
    params.update(over)
    return params


def frame(arbitration_id: int, data: bytes | str, **kw) -> can.Message:
    data = bytes.fromhex(data) if isinstance(data, str) else data
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data), **kw)


# ------------------------------------------------------------------------------------------ golden


@pytest.mark.parametrize(
    ("command", "truncated", "rounded"),
    [
        ((0, 0, 0, 0, 1.0), "7F FF 7F F0 00 00 08 CC", "80 00 80 00 00 00 08 CC"),  # E1, pure torque
        ((1.0, -2.0, 20, 0.5, 0.5), "8A 3C 77 70 A3 19 98 65", "8A 3D 77 70 A4 19 A8 66"),  # E2
        ((0, 0, 0, 0, 0), "7F FF 7F F0 00 00 07 FF", "80 00 80 00 00 00 08 00"),  # E4, limp
    ],
)
def test_golden_commands_truncate_like_the_firmware(command, truncated, rounded):
    data = pack_command(*command, DM_J4310)
    assert data == bytes.fromhex(truncated)
    assert data != bytes.fromhex(rounded)


def test_golden_e2_decodes_back_within_one_lsb():
    lsb = (25 / 65535, 60 / 4095, 500 / 4095, 5 / 4095, 20 / 4095)
    expected = (0.99966, -2.0, 19.902, 0.49939, 0.49573)
    decoded = unpack_command(bytes.fromhex("8A3C7770A3199865"), DM_J4310)
    for got, want, step in zip(decoded, expected, lsb, strict=True):
        assert abs(got - want) <= step


def test_golden_damiao_reply():
    reply = unpack_reply(bytes.fromhex("118A3D7FF80C1E20"), DM_J4310, "damiao")
    assert reply.motor_id == 1 and reply.code == 0x1 and mit.damiao_fault(reply.code) is None
    assert reply.p == pytest.approx(1.00004, abs=1e-5)
    assert reply.v == pytest.approx(-0.00733, abs=1e-5)
    assert reply.tau == pytest.approx(0.0611, abs=1e-4)
    assert reply.temperatures == (30.0, 32.0)

    j, state = mit.MitDriver(damiao_params(), N).decode(frame(0x11, "118A3D7FF80C1E20"))
    assert j == 0 and state.status == 0x1 and state.fault is None
    assert state.q == pytest.approx(1.00004, abs=1e-5) and state.temperatures == (30.0, 32.0)


def test_golden_mini_cheetah_six_byte_reply():
    ranges = Ranges(12.5, 65.0, 18.0)
    reply = unpack_reply(bytes.fromhex("0180008007FF"), ranges, "classic")
    assert reply.motor_id == 1 and reply.code == 0 and reply.temperatures == ()
    assert reply.p == pytest.approx(0.00019, abs=1e-5)
    assert reply.v == pytest.approx(0.0159, abs=1e-4)
    assert reply.tau == pytest.approx(-0.0044, abs=1e-4)

    driver = mit.MitDriver(classic_params(reply_dlc=6), N)
    j, state = driver.decode(frame(0x000, "0180008007FF"))
    assert j == 0 and state.fault is None and state.tau == pytest.approx(-0.0044, abs=1e-4)


def test_reply_pack_unpack_round_trip_both_variants():
    for variant, dlc in (("damiao", 8), ("classic", 8), ("classic", 6)):
        data = pack_reply(3, 1.0, -2.0, 0.5, DM_J4310, variant, code=0x1 if variant == "damiao" else 0,
                          temperatures=(30, 32) if variant == "damiao" else (40,), dlc=dlc)
        reply = unpack_reply(data, DM_J4310, variant)
        assert len(data) == dlc and reply.motor_id == 3
        assert reply.p == pytest.approx(1.0, abs=25 / 65535)
        assert reply.v == pytest.approx(-2.0, abs=60 / 4095)
        assert reply.tau == pytest.approx(0.5, abs=T_LSB)
    # Mid-code values of the golden reply re-encode to its bytes (truncation: x at a code's centre).
    mid = (uint_to_float(35389.5, -12.5, 12.5, 16), uint_to_float(2047.5, -30, 30, 12),
           uint_to_float(2060.5, -10, 10, 12))
    assert pack_reply(1, *mid, DM_J4310, "damiao", code=1, temperatures=(30, 32)) == bytes.fromhex("118A3D7FF80C1E20")


def test_special_frames():
    assert mit.special_frame(mit.ENABLE) == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert mit.special_frame(mit.DISABLE) == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert mit.special_frame(mit.SET_ZERO) == bytes.fromhex("FFFFFFFFFFFFFFFE")
    assert mit.special_frame(mit.CLEAR_ERROR) == bytes.fromhex("FFFFFFFFFFFFFFFB")
    assert mit.refresh_request(0x102) == bytes.fromhex("0201CC0000000000")

    driver = mit.MitDriver(damiao_params(), N)
    for frames, code in ((driver.enable_frames(), 0xFC), (driver.disable_frames(), 0xFD),
                         (driver.set_zero_frames(), 0xFE), (driver.clear_error_frames(), 0xFB)):
        assert [m.arbitration_id for m in frames] == CMD_IDS
        assert all(bytes(m.data) == b"\xff" * 7 + bytes([code]) and not m.is_extended_id for m in frames)
    with pytest.raises(DriverError, match="damiao"):
        mit.MitDriver(classic_params(), N).clear_error_frames()


def test_status_texts():
    assert mit.damiao_fault(0x0) is None and mit.damiao_fault(0x1) is None
    assert mit.damiao_fault(0xA) == "over-current" and mit.damiao_fault(0xD).startswith("communication lost")
    assert mit.damiao_fault(0x3) == "unknown status 0x3"  # undefined codes are treated as faults
    assert mit.ak_fault(0) is None and mit.ak_fault(6) == "phase-current unbalance"
    assert mit.ak_fault(9) == "unknown error code 9"


# ---------------------------------------------------------------------------------------- clamping


def test_float_to_uint_truncates_and_clamps():
    assert float_to_uint(0.0, -12.5, 12.5, 16) == 32767
    assert uint_to_float(32767, -12.5, 12.5, 16) == pytest.approx(-0.00019, abs=1e-5)
    assert float_to_uint(12.5, -12.5, 12.5, 16) == 0xFFFF
    assert float_to_uint(1e9, -12.5, 12.5, 16) == 0xFFFF
    assert float_to_uint(-1e9, -10, 10, 12) == 0
    assert float_to_uint(float("inf"), -10, 10, 12) == 0xFFF
    with pytest.raises(ValueError):
        float_to_uint(float("nan"), -10, 10, 12)


def test_out_of_range_position_and_torque_clamp_and_never_wrap():
    data = pack_command(100.0, -100.0, 1e4, 1e4, 25.0, DM_J4310)
    ints = (data[0] << 8 | data[1], data[2] << 4 | data[3] >> 4, (data[3] & 0xF) << 8 | data[4],
            data[5] << 4 | data[6] >> 4, (data[6] & 0xF) << 8 | data[7])
    assert ints == (0xFFFF, 0, 0xFFF, 0xFFF, 0xFFF)
    assert pack_command(-13.0, 31.0, -1, -1, -10.01, DM_J4310)[0:2] == b"\x00\x00"


def test_cycle_is_pure_torque_and_clamps():
    driver = mit.MitDriver(damiao_params(), N)
    tau = np.array([1.0, -1.0, 25.0, -25.0, 0.0, 9.99])
    cf = driver.cycle(tau)
    assert cf.expected == N and [m.arbitration_id for m in cf.frames] == CMD_IDS
    assert all(len(m.data) == 8 and m.dlc == 8 and not m.is_extended_id for m in cf.frames)
    for m, t in zip(cf.frames, tau, strict=True):
        p, v, kp, kd, t_ff = unpack_command(bytes(m.data), DM_J4310)
        assert (m.data[3] & 0xF, m.data[4], m.data[5], m.data[6] >> 4) == (0, 0, 0, 0)  # kp = kd = 0 codes
        assert kp == 0.0 and kd == 0.0
        assert t_ff == pytest.approx(np.clip(t, -10, 10), abs=T_LSB)
    assert bytes(cf.frames[0].data) == bytes.fromhex("7FFF7FF0000008CC")  # E1
    assert (cf.frames[2].data[6] & 0xF, cf.frames[2].data[7]) == (0xF, 0xFF)  # +25 → top code
    assert (cf.frames[3].data[6] & 0xF, cf.frames[3].data[7]) == (0x0, 0x00)  # −25 → bottom code


def test_cycle_refuses_non_finite_or_misshapen_torque():
    driver = mit.MitDriver(damiao_params(), N)
    with pytest.raises(SafetyFault, match=r"\[3\]"):
        driver.cycle(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError):
        driver.cycle(np.zeros(5))


# ---------------------------------------------------------------------------------------- decoding


def test_decode_errors_and_foreign_frames():
    dm = mit.MitDriver(damiao_params(), N)
    with pytest.raises(DecodeError, match="DLC"):
        dm.decode(frame(0x11, "118A3D7FF80C"))
    with pytest.raises(DecodeError, match="reply_ids"):  # ID nibble 2 on joint 1's MST_ID: swapped IDs
        dm.decode(frame(0x11, "128A3D7FF80C1E20"))
    assert dm.decode(frame(0x01, "7FFF7FF0000008CC")) is None  # our own command, echoed
    assert dm.decode(frame(0x7FF, mit.refresh_request(1))) is None
    assert dm.decode(frame(0x21, "118A3D7FF80C1E20")) is None  # another arm
    ext = can.Message(arbitration_id=0x11, data=bytes.fromhex("118A3D7FF80C1E20"), is_extended_id=True)
    assert dm.decode(ext) is None

    cl = mit.MitDriver(classic_params(), N)
    with pytest.raises(DecodeError, match="unknown motor id 9"):
        cl.decode(frame(0x000, "0980008007FF1E00"))
    with pytest.raises(DecodeError, match="DLC"):
        cl.decode(frame(0x000, "0180008007FF"))  # configured for 8-byte replies
    assert cl.decode(frame(0x001, "7FFF7FF0000008CC")) is None


@pytest.mark.parametrize("nibble", range(16))
def test_damiao_status_nibble_sets_fault(nibble):
    data = bytes([nibble << 4 | 0x1]) + bytes.fromhex("8A3D7FF80C1E20")
    _, state = mit.MitDriver(damiao_params(), N).decode(frame(0x11, data))
    assert state.status == nibble
    if nibble in (0, 1):
        assert state.fault is None
    else:
        assert state.fault == mit.damiao_fault(nibble) and state.fault
    if nibble >= 8 and nibble != 0xF:
        assert state.fault == mit.DAMIAO_STATUS[nibble]


@pytest.mark.parametrize(("code", "text"), [(0, None), (1, "over-temperature"), (2, "over-current"),
                                            (5, "encoder fault"), (200, "unknown error code 200")])
def test_ak_error_byte_sets_fault(code, text):
    _, state = mit.MitDriver(classic_params(), N).decode(frame(0x000, bytes.fromhex("0380008007FF28") + bytes([code])))
    assert state.fault == text and state.status == code and state.temperatures == (40.0,)


def test_direction_and_offset_mapping():
    params = damiao_params(direction=[1, -1, 1, -1, 1, -1], offset=[0.0, 0.5, -0.25, 0.0, 0.0, 1.0])
    driver = mit.MitDriver(params, N)
    motor = pack_reply(2, 1.0, 2.0, 3.0, DM_J4310, "damiao", code=1)
    _, state = driver.decode(frame(0x12, motor))
    assert state.q == pytest.approx(-1.0 + 0.5, abs=1e-3)
    assert state.v == pytest.approx(-2.0, abs=0.02) and state.tau == pytest.approx(-3.0, abs=0.01)
    # Joint torque +2 on a reversed joint is −2 at the motor.
    t_ff = unpack_command(bytes(driver.cycle(np.full(N, 2.0)).frames[1].data), DM_J4310)[4]
    assert t_ff == pytest.approx(-2.0, abs=T_LSB)

    # Round trip host → device → arm → device → host reproduces joint values.
    arm = FakeArm(N, q=[0.3, -0.7, 1.2, 0.1, -2.0, 0.9], v=[0.5, -1.0, 0.0, 2.0, -0.2, 0.3])
    device = mit.MitDevice(params, N)
    for m in driver.enable_frames():
        device.handle(m, arm)
    tau = np.array([1.0, -2.0, 3.0, 0.5, -0.5, 4.0])
    replies = [r for m in driver.cycle(tau).frames for r in device.handle(m, arm)]
    np.testing.assert_allclose(arm.tau, tau, atol=T_LSB)
    for r in replies:
        j, s = driver.decode(r)
        assert s.q == pytest.approx(arm.q[j], abs=25 / 65535) and s.v == pytest.approx(arm.v[j], abs=60 / 4095)


# -------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("params", "key", "value"),
    [
        (damiao_params(command_ids=[1, 2, 3, 3, 5, 6]), "command_ids", "[1, 2, 3, 3, 5, 6]"),
        (damiao_params(command_ids=[1, 2, 3]), "command_ids", "[1, 2, 3]"),
        (damiao_params(t_max=[10, 10, 10]), "t_max", "[10, 10, 10]"),
        (damiao_params(reply_ids=[0, 0x12, 0x13, 0x14, 0x15, 0x16]), "reply_ids", "[0, 18, 19, 20, 21, 22]"),
        (damiao_params(reply_ids=[0x11, 0x12, 0x13, 0x14, 0x15, 0x01]), "reply_ids", "[17, 18, 19, 20, 21, 1]"),
        (damiao_params(variant="cubemars"), "variant", "'cubemars'"),
        ({k: v for k, v in damiao_params().items() if k != "command_ids"}, "command_ids", "required"),
        ({k: v for k, v in damiao_params().items() if k != "t_max"}, "t_max", "required"),
        (damiao_params(command_ids=[1, 2, 3, 4, 5, 0x800]), "command_ids", "2048"),
        (damiao_params(command_ids=[1, 2, 3, 4, 5, 0x7FF]), "command_ids", "2047"),
        (damiao_params(direction=[1, 1, 0.5, 1, 1, 1]), "direction", "0.5"),
        (damiao_params(v_max=-30), "v_max", "-30"),
        (damiao_params(kp_max=True), "kp_max", "True"),
        (damiao_params(offset="0"), "offset", "'0'"),
        (damiao_params(directon=-1), "directon", "-1"),  # a typo must not silently mean +1
        (damiao_params(master_id=0), "master_id", "0"),  # classic-only key
        (classic_params(master_id=3), "master_id", "3"),
        (classic_params(command_ids=[1, 2, 3, 4, 5, 0x100]), "command_ids", "256"),
        (classic_params(reply_dlc=5), "reply_dlc", "5"),
        (classic_params(reply_timeout_s=0), "reply_timeout_s", "0"),
        (classic_params(reply_dlc=True), "reply_dlc", "True"),
        (damiao_params(reply_ids=[0x11, 0x12, 0x13, 0x14, 0x15, 0x7FF]), "reply_ids", "2047"),
        (damiao_params(watchdog_s="1"), "watchdog_s", "'1'"),
        (damiao_params(watchdog_s=None), "watchdog_s", "None"),  # only an absent key takes the default
        (damiao_params(kd_max=None), "kd_max", "None"),
    ],
)
def test_parameter_errors_name_the_key_and_value(params, key, value):
    with pytest.raises(DriverError) as info:
        mit.MitDriver(params, N)
    message = str(info.value)
    assert f"driver.params.{key}" in message and value in message and "\n" not in message
    with pytest.raises(DriverError):
        mit.MitDevice(params, N)


def test_parameter_defaults_and_scalars():
    c = mit.MitDriver(classic_params(), N).config
    assert c.reply_ids == (0,) and c.reply_dlc == 8 and c.direction == (1,) * N and c.offset == (0.0,) * N
    assert c.ranges[0] == Ranges(12.5, 65.0, 18.0, 500.0, 5.0)
    c = mit.MitDriver(damiao_params(t_max=[10, 10, 10, 28, 28, 28], kd_max=2.5), N).config
    assert c.ranges[3].t_max == 28 and c.ranges[0].kd_max == 2.5


def test_reply_filters():
    assert mit.MitDriver(damiao_params(), N).reply_filters() == [
        {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in MST_IDS]
    assert mit.MitDriver(classic_params(master_id=0x7F0), N).reply_filters() == [
        {"can_id": 0x7F0, "can_mask": 0x7FF, "extended": False}]


# -------------------------------------------------------------------------------------------- bus


def test_frame_bits_match_the_reference_table():
    assert [mit.frame_bits(n) for n in (8, 6, 4, 0)] == [135, 115, 95, 55]
    assert [mit.frame_bits(n, worst_case=False) for n in (8, 6, 4, 0)] == [111, 95, 79, 47]


def test_bits_per_cycle():
    bits = mit.MitDriver(damiao_params(), N).bits_per_cycle()
    assert bits == 12 * 135 == 1620
    assert bits / 1_000_000 == pytest.approx(1620e-6)  # seconds at 1 Mbit/s; §3: 1620 µs → 617 Hz
    assert mit.MitDriver(classic_params(reply_dlc=6), N).bits_per_cycle() == 6 * (135 + 115) == 1500


# --------------------------------------------------------------------------- device and host together


class FakeArm:
    """Just enough of hilctl.driver.EmulatedArm, plus the optional clear_fault."""

    def __init__(self, n, q=None, v=None):
        self.q = list(q or [0.0] * n)
        self.v = list(v or [0.0] * n)
        self.tau = [0.0] * n
        self.on = [False] * n
        self.faults: list[str | None] = [None] * n
        self.torque_calls: list[tuple[int, float]] = []

    def state(self, j):
        return self.q[j], self.v[j], self.tau[j]

    def set_torque(self, j, tau):
        self.torque_calls.append((j, tau))
        self.tau[j] = tau

    def set_enabled(self, j, enabled):
        self.on[j] = enabled

    def enabled(self, j):
        return self.on[j]

    def zero_position(self, j):
        self.q[j] = 0.0

    def fault(self, j):
        return self.faults[j]

    def clear_fault(self, j):
        self.faults[j] = None


def exchange(device, driver, arm, msg):
    replies = device.handle(msg, arm)
    assert len(replies) == 1
    return driver.decode(replies[0])


@pytest.fixture(params=["damiao", "classic"])
def pair(request):
    params = damiao_params() if request.param == "damiao" else classic_params(t_max=10.0, v_max=30.0)
    return mit.MitDriver(params, N), mit.MitDevice(params, N), FakeArm(N)


def test_enable_then_torque_command(pair):
    driver, device, arm = pair
    j, state = exchange(device, driver, arm, driver.enable_frames()[2])
    assert j == 2 and arm.on[2] and state.fault is None
    if driver.config.variant == "damiao":
        assert state.status == 0x1
    tau = np.zeros(N)
    tau[2] = 1.0
    exchange(device, driver, arm, driver.cycle(tau).frames[2])
    assert arm.tau[2] == pytest.approx(uint_to_float(2252, -10, 10, 12))  # the quantised 1 N·m
    assert arm.tau[2] == pytest.approx(1.0, abs=T_LSB)


def test_reply_carries_the_state_from_before_the_command(pair):
    driver, device, arm = pair
    device.handle(driver.enable_frames()[0], arm)
    arm.q[0], arm.v[0] = 0.5, 1.5
    _, first = exchange(device, driver, arm, driver.cycle(np.full(N, 2.0)).frames[0])
    assert first.tau == pytest.approx(0.0, abs=T_LSB) and arm.tau[0] == pytest.approx(2.0, abs=T_LSB)
    assert first.q == pytest.approx(0.5, abs=1e-3) and first.v == pytest.approx(1.5, abs=0.02)
    arm.q[0], arm.v[0] = 0.7, -1.0  # the arm moves between frames
    _, second = exchange(device, driver, arm, driver.cycle(np.full(N, -3.0)).frames[0])
    assert second.tau == pytest.approx(2.0, abs=T_LSB) and arm.tau[0] == pytest.approx(-3.0, abs=T_LSB)
    assert second.q == pytest.approx(0.7, abs=1e-3) and second.v == pytest.approx(-1.0, abs=0.02)


def test_device_applies_the_mit_law_with_quantised_values():
    params = damiao_params()
    device, arm = mit.MitDevice(params, N), FakeArm(N, q=[0.9] * N, v=[0.1] * N)
    arm.on[0] = True
    data = pack_command(1.0, -2.0, 20, 0.5, 0.5, DM_J4310)  # E2
    device.handle(frame(0x01, data), arm)
    p, v, kp, kd, t = unpack_command(data, DM_J4310)
    assert arm.tau[0] == pytest.approx(kp * (p - 0.9) + kd * (v - 0.1) + t)
    device.handle(frame(0x01, pack_command(12.5, 0, 500, 0, 10, DM_J4310)), arm)
    assert arm.tau[0] == pytest.approx(10.0)  # the motor saturates at its own torque range


def test_disabled_motor_replies_and_applies_no_torque(pair):
    driver, device, arm = pair
    _, state = exchange(device, driver, arm, driver.cycle(np.full(N, 5.0)).frames[1])
    assert state.fault is None and arm.tau[1] == 0.0 and not any(t for _, t in arm.torque_calls)
    if driver.config.variant == "damiao":
        assert state.status == 0x0
    device.handle(driver.enable_frames()[1], arm)
    device.handle(driver.cycle(np.full(N, 5.0)).frames[1], arm)
    assert arm.tau[1] == pytest.approx(5.0, abs=T_LSB)
    exchange(device, driver, arm, driver.disable_frames()[1])
    assert not arm.on[1] and arm.tau[1] == 0.0
    device.handle(driver.cycle(np.full(N, 5.0)).frames[1], arm)
    assert arm.tau[1] == 0.0


@pytest.mark.parametrize(("name", "damiao_code", "ak_code"), [
    ("overcurrent", 0xA, 2), ("over-temp", 0xB, 1), ("undervoltage", 0x9, 4), ("overvoltage", 0x8, 3),
    ("something odd", 0xE, 2),
])
def test_injected_fault_is_reported_and_applies_no_torque(name, damiao_code, ak_code):
    for params, code in ((damiao_params(), damiao_code), (classic_params(t_max=10.0), ak_code)):
        driver, device, arm = mit.MitDriver(params, N), mit.MitDevice(params, N), FakeArm(N)
        device.handle(driver.enable_frames()[4], arm)
        arm.faults[4] = name
        _, state = exchange(device, driver, arm, driver.cycle(np.full(N, 3.0)).frames[4])
        assert state.status == code and state.fault is not None
        assert arm.tau[4] == 0.0 and not arm.on[4]
        _, state = exchange(device, driver, arm, driver.enable_frames()[4])  # cannot re-enable while faulted
        assert state.status == code and not arm.on[4]


def test_clear_error_frame_clears_a_damiao_fault():
    driver, device, arm = mit.MitDriver(damiao_params(), N), mit.MitDevice(damiao_params(), N), FakeArm(N)
    arm.faults[0] = "overcurrent"
    _, state = exchange(device, driver, arm, driver.enable_frames()[0])
    assert state.fault == "over-current"
    _, state = exchange(device, driver, arm, driver.clear_error_frames()[0])
    assert state.fault is None and state.status == 0x0 and arm.faults[0] is None
    _, state = exchange(device, driver, arm, driver.enable_frames()[0])
    assert state.status == 0x1 and arm.on[0]


def test_device_refresh_zero_and_foreign_frames():
    driver, device, arm = mit.MitDriver(damiao_params(), N), mit.MitDevice(damiao_params(), N), FakeArm(N)
    arm.q[3] = 1.25
    (reply,) = device.handle(frame(0x7FF, mit.refresh_request(0x04)), arm)
    j, state = driver.decode(reply)
    assert reply.arbitration_id == 0x14 and j == 3 and state.q == pytest.approx(1.25, abs=1e-3)
    assert not any(arm.on) and arm.torque_calls == []
    assert device.handle(frame(0x7FF, mit.refresh_request(0x09)), arm) == []
    # A register read (RID 21, PMAX) is answered on MST_ID with PMAX = 12.5 as float32 LE (0x41480000).
    (reply,) = device.handle(frame(0x7FF, bytes.fromhex("0400331500000000")), arm)
    assert (reply.arbitration_id, bytes(reply.data)) == (0x14, bytes.fromhex("0400331500004841"))
    assert device.handle(frame(0x09, "7FFF7FF0000008CC"), arm) == []
    assert device.handle(frame(0x11, "118A3D7FF80C1E20"), arm) == []  # a reply ID is not a command ID
    assert device.handle(frame(0x01, "7FFF7FF000"), arm) == []
    (reply,) = device.handle(driver.set_zero_frames()[3], arm)
    assert driver.decode(reply)[1].q == pytest.approx(1.25, abs=1e-3) and arm.q[3] == 0.0


def test_classic_device_replies_on_the_master_id():
    params = classic_params(master_id=0x7F0, reply_dlc=6)
    device, arm = mit.MitDevice(params, N), FakeArm(N)
    (reply,) = device.handle(frame(0x05, mit.special_frame(mit.ENABLE)), arm)
    assert reply.arbitration_id == 0x7F0 and reply.dlc == 6 and reply.data[0] == 0x05 and arm.on[4]
    # FF…FB means nothing special to classic firmware: it is a full-scale command, answered as one.
    assert len(device.handle(frame(0x05, mit.special_frame(mit.CLEAR_ERROR)), arm)) == 1


# ------------------------------------------------------------------------------ bring-up / shut-down


class DeviceTransport:
    """A scripted transport: frames go to an emulated device; collect decodes its replies. Joints in
    `silent` never answer; `fail_collect` / `fail_send` make those calls raise."""

    def __init__(self, params, arm=None, silent=()):
        self.device = mit.MitDevice(params, N)
        self.arm = arm or FakeArm(N)
        self.silent = set(silent)
        self.sent: list[can.Message] = []
        self.pending: list[can.Message] = []
        self.fail_collect = self.fail_send = False

    def send(self, frames):
        if self.fail_send:
            raise can.CanOperationError("Transmit buffer full")
        for m in frames:
            self.sent.append(m)
            self.pending += self.device.handle(m, self.arm)

    def collect(self, driver, expected, timeout_s):
        assert timeout_s > 0
        if self.fail_collect:
            raise can.CanOperationError("bus off")
        states = {}
        for m in self.pending:
            decoded = driver.decode(m)
            if decoded is not None and decoded[0] not in self.silent:
                states[decoded[0]] = decoded[1]
        self.pending = []
        return states


def configured(driver):
    """A driver whose motors' configuration was read and checked already (the preflight's job): these
    tests are about the enable phase; the configuration lock has tests of its own below."""
    driver.motors = [{} for _ in range(driver.n)]
    return driver


def specials(frames, code):
    return [m.arbitration_id for m in frames if bytes(m.data) == mit.special_frame(code)]


@pytest.mark.parametrize("params", [damiao_params(), classic_params()])
def test_bring_up_enables_then_commands_zero_torque(params):
    driver, transport = configured(mit.MitDriver(params, N)), DeviceTransport(params)
    states = driver.bring_up(transport)
    assert sorted(states) == list(range(N)) and all(s.fault is None for s in states.values())
    assert specials(transport.sent[:N], mit.ENABLE) == CMD_IDS
    assert [bytes(m.data) for m in transport.sent[N:]] == [bytes(m.data) for m in driver.cycle(np.zeros(N)).frames]
    assert len(transport.sent) == 2 * N and all(transport.arm.on)


def test_bring_up_names_a_silent_joint_and_disables_everything():
    driver, transport = configured(mit.MitDriver(damiao_params(), N)), DeviceTransport(damiao_params(), silent={2})
    with pytest.raises(DriverError, match=r"joint 3 \(ID 0x003\) did not answer") as info:
        driver.bring_up(transport)
    assert "joint 1 " not in str(info.value) and "\n" not in str(info.value)
    assert specials(transport.sent[-N:], mit.DISABLE) == CMD_IDS
    assert not any(transport.arm.on)


def test_bring_up_names_a_faulted_joint_and_disables_everything():
    arm = FakeArm(N)
    arm.faults[1] = "overtemp"
    driver, transport = mit.MitDriver(damiao_params(), N), DeviceTransport(damiao_params(), arm)
    with pytest.raises(DriverError, match=r"joint 2 .*MOS over-temperature"):
        driver.bring_up(transport)
    assert specials(transport.sent[-N:], mit.DISABLE) == CMD_IDS and not any(arm.on)


def test_bring_up_turns_transport_errors_into_driver_errors_after_disabling():
    class Failing(DeviceTransport):
        def collect(self, driver, expected, timeout_s):
            raise DecodeError("reply on 0x011 has DLC 6, expected 8")

    driver, transport = configured(mit.MitDriver(damiao_params(), N)), Failing(damiao_params())
    with pytest.raises(DriverError, match=r"failed \(DecodeError: reply on 0x011 has DLC 6"):
        driver.bring_up(transport)
    assert specials(transport.sent[-N:], mit.DISABLE) == CMD_IDS and not any(transport.arm.on)


def test_a_damiao_motor_disabled_while_running_is_a_fault():
    driver, transport = mit.MitDriver(damiao_params(), N), DeviceTransport(damiao_params())
    disabled = frame(0x13, pack_reply(3, 0.0, 0.0, 0.0, DM_J4310, "damiao", code=0x0))
    assert driver.decode(disabled)[1].fault is None  # before bring-up: just a disabled motor
    driver.bring_up(transport)
    assert driver.decode(disabled)[1].fault == "disabled while running"
    driver.shut_down(transport)
    assert driver.decode(disabled)[1].fault is None


def test_bring_up_with_a_dead_bus_says_disable_failed():
    driver, transport = configured(mit.MitDriver(damiao_params(), N)), DeviceTransport(damiao_params())
    transport.fail_send = True
    with pytest.raises(DriverError, match="DISABLE FAILED"):
        driver.bring_up(transport)


def test_shut_down_sends_zero_torque_then_disable():
    driver, transport = mit.MitDriver(damiao_params(), N), DeviceTransport(damiao_params())
    driver.bring_up(transport)
    transport.sent.clear()
    driver.shut_down(transport)
    zero = [bytes(m.data) for m in driver.cycle(np.zeros(N)).frames]
    assert [bytes(m.data) for m in transport.sent[:N]] == zero
    assert specials(transport.sent[N:], mit.DISABLE) == CMD_IDS and len(transport.sent) == 2 * N
    assert not any(transport.arm.on)


def test_shut_down_never_raises():
    driver, transport = mit.MitDriver(damiao_params(), N), DeviceTransport(damiao_params())
    transport.fail_collect = True
    assert driver.shut_down(transport) is None  # collect raises every time
    assert specials(transport.sent, mit.DISABLE) == CMD_IDS and not any(transport.arm.on)
    transport.fail_send = True
    sent = len(transport.sent)
    assert driver.shut_down(transport) is None  # send raises too
    assert len(transport.sent) == sent and not any(transport.arm.on)  # nothing went out, nothing was enabled


def test_shut_down_retries_disable_for_silent_joints():
    driver, transport = mit.MitDriver(damiao_params(), N), DeviceTransport(damiao_params(), silent={4})
    driver.shut_down(transport)
    assert specials(transport.sent, mit.DISABLE) == CMD_IDS + [CMD_IDS[4]]


def test_probe_reads_state_without_enabling():
    arm = FakeArm(N, q=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    driver, transport = mit.MitDriver(damiao_params(), N), DeviceTransport(damiao_params(), arm)
    states = driver.probe(transport)
    assert [m.arbitration_id for m in transport.sent] == [0x7FF] * N
    assert [bytes(m.data[:3]) for m in transport.sent] == [bytes([i, 0, 0xCC]) for i in CMD_IDS]
    assert [round(states[j].q, 3) for j in range(N)] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    assert all(s.status == 0 for s in states.values()) and not any(arm.on) and arm.torque_calls == []

    driver, transport = mit.MitDriver(classic_params(), N), DeviceTransport(classic_params())
    transport.arm.on = [True] * N  # a motor left enabled: the probe's FD leaves it disabled
    states = driver.probe(transport)
    assert specials(transport.sent, mit.DISABLE) == CMD_IDS and sorted(states) == list(range(N))
    assert not any(transport.arm.on)


# ---------------------------------------------------------------------------------------- loading


def test_loads_through_the_entry_point():
    info = load("mit")
    assert info.driver is mit.DRIVER and info.device is mit.DEVICE
    assert issubclass(info.driver, Driver) and issubclass(info.device, Device)
    assert info.driver.name == info.device.name == "mit"
    driver = info.driver(damiao_params(), N)
    assert isinstance(driver.decode(frame(0x11, "118A3D7FF80C1E20"))[1], JointState)
