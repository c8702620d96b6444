"""Property-based tests (hypothesis) of the MIT-mode and CiA 402 codecs: round trips within one LSB,
clamping that never wraps, non-finite input refused, and decoders / the MIT emulator that never crash on
random frames. Offline: no CAN bus is opened. Reference: docs/can-protocols.md §1.3 (truncating mapping)
and §2.2 (‰ of 0x6076, increments)."""

from __future__ import annotations

import math
import struct

import can
import numpy as np
import pytest
from canopen.profiles.p402 import State402
from hilctl_drivers import cia402, mit, mit_burst
from hilctl_drivers.mit import Ranges, float_to_uint, pack_command, pack_reply, unpack_command, unpack_reply
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hilctl.driver import DecodeError, JointState
from hilctl.errors import SafetyFault

N = 6
CMD_IDS = [0x01, 0x02, 0x03, 0x04, 0x05, 0x06]
MST_IDS = [0x11, 0x12, 0x13, 0x14, 0x15, 0x16]
NODES = [1, 2, 3, 4, 5, 6]
CPR = 20860.756  # increments per rad
RATED = 10000  # mNm

DAMIAO = {"variant": "damiao", "command_ids": CMD_IDS, "reply_ids": MST_IDS, "p_max": 12.5, "v_max": 30.0,
          "t_max": 10.0}
CLASSIC = {"variant": "classic", "command_ids": CMD_IDS, "master_id": 0, "p_max": 12.5, "v_max": 30.0,
           "t_max": 10.0}
CIA = {"node_ids": NODES, "counts_per_rad": CPR, "rated_torque_mNm": RATED}

I16_MIN, I16_MAX = -(1 << 15), (1 << 15) - 1
I32_MIN, I32_MAX = -(1 << 31), (1 << 31) - 1


def fast(max_examples: int) -> settings:
    # database=None: no example database written next to the sources; the pinned @examples are the memory.
    return settings(max_examples=max_examples, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


# -------------------------------------------------------------------------------------- MIT helpers

# (field, bits, Ranges attribute, symmetric ±max; otherwise 0..max), in command order (§1.1).
FIELDS = (("p", 16, "p_max", True), ("v", 12, "v_max", True), ("kp", 12, "kp_max", False),
          ("kd", 12, "kd_max", False), ("t", 12, "t_max", True))
FIELD_NAMES = tuple(f[0] for f in FIELDS)
BITS = {name: bits for name, bits, _, _ in FIELDS}

ranges_st = st.builds(Ranges, p_max=st.floats(1, 100), v_max=st.floats(1, 100), t_max=st.floats(0.5, 500),
                      kp_max=st.floats(1, 1000), kd_max=st.floats(0.1, 50))


def bounds(r: Ranges, field: str) -> tuple[float, float]:
    _, _, attr, symmetric = next(f for f in FIELDS if f[0] == field)
    hi = getattr(r, attr)
    return (-hi if symmetric else 0.0), hi


def lsb(lo: float, hi: float, bits: int) -> float:
    return (hi - lo) / ((1 << bits) - 1)


def tiny(lo: float, hi: float) -> float:
    """Float noise of one scaling step, far below one LSB (≥ span/65535)."""
    return 1e-9 * (hi - lo)


def assert_truncated_round_trip(x: float, y: float, lo: float, hi: float, bits: int) -> None:
    """y = decode(encode(x)) for x in [lo, hi]: within one LSB and, since the encoder truncates, never above x."""
    assert y <= x + tiny(lo, hi), f"decoded {y!r} above {x!r}: the encoder must truncate, not round"
    assert x - y <= lsb(lo, hi, bits) + tiny(lo, hi), f"decoded {y!r} more than one LSB below {x!r}"


def command_codes(data: bytes) -> dict[str, int]:
    """The five integers of a command frame, read with the bit layout of §1.1 (independent of mit.py)."""
    bits = int.from_bytes(data, "big")
    return {"p": bits >> 48, "v": bits >> 36 & 0xFFF, "kp": bits >> 24 & 0xFFF, "kd": bits >> 12 & 0xFFF,
            "t": bits & 0xFFF}


def command_with(field: str, x: float) -> list[float]:
    """(p, v, kp, kd, t) with every field 0 except `field` = x."""
    return [x if name == field else 0.0 for name in FIELD_NAMES]


@st.composite
def in_range_commands(draw):
    r = draw(ranges_st)
    values = [draw(st.floats(*bounds(r, name)), label=name) for name in FIELD_NAMES]
    return r, values


@st.composite
def beyond_range(draw, side: str):
    """(ranges, field, x) with x at or beyond one end of the field's range, ±1e9 and ±inf included."""
    r = draw(ranges_st)
    field = draw(st.sampled_from(FIELD_NAMES))
    lo, hi = bounds(r, field)
    if side == "high":
        x = draw(st.one_of(st.floats(min_value=hi), st.sampled_from([1e9, 1e300, math.inf])))
    else:
        x = draw(st.one_of(st.floats(max_value=lo), st.sampled_from([-1e9, -1e300, -math.inf])))
    return r, field, x


# ------------------------------------------------------------------------------ 1. MIT round trips


@fast(300)
@given(r=ranges_st, t=st.floats(allow_nan=False, allow_infinity=True, width=64))
@example(r=Ranges(12.5, 30.0, 10.0), t=10.0).via("the top end exactly")
@example(r=Ranges(12.5, 30.0, 10.0), t=-10.0).via("the bottom end exactly")
def test_a_pure_torque_command_from_its_head_is_pack_commands_frame(r, t):
    """The host's cycle encodes only T (the rest of a pure torque command is fixed per motor): the bytes are
    pack_command's, clamping included."""
    assert mit.torque_command(mit.torque_command_head(r), t, r) == pack_command(0.0, 0.0, 0.0, 0.0, t, r)


@fast(300)
@given(case=in_range_commands())
@example(case=(mit.DM_J4310, [12.5, -30.0, 500.0, 0.0, -10.0]))
@example(case=(mit.DM_J4310, [0.0, 0.0, 0.0, 0.0, 1.0]))
def test_mit_command_round_trip_within_one_lsb_and_truncating(case):
    r, values = case
    decoded = unpack_command(pack_command(*values, r), r)
    for (name, bits, _, _), x, y in zip(FIELDS, values, decoded, strict=True):
        lo, hi = bounds(r, name)
        assert lo <= y <= hi
        assert_truncated_round_trip(x, y, lo, hi, bits)


@fast(300)
@given(lo_hi=st.tuples(st.floats(-1e3, 0), st.floats(0.1, 1e3)), bits=st.sampled_from([12, 16]),
       a=st.floats(allow_nan=False), b=st.floats(allow_nan=False))
def test_float_to_uint_is_monotone_and_in_range(lo_hi, bits, a, b):
    lo, hi = lo_hi[0], lo_hi[0] + lo_hi[1]
    ua, ub = float_to_uint(a, lo, hi, bits), float_to_uint(b, lo, hi, bits)
    assert 0 <= ua <= (1 << bits) - 1 and 0 <= ub <= (1 << bits) - 1
    if a <= b:
        assert ua <= ub


@fast(200)
@given(r=ranges_st, data=st.data(), motor_id=st.integers(0, 0x7FF), code=st.integers(0, 0xFF),
       temps=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)))
def test_damiao_reply_round_trip(r, data, motor_id, code, temps):
    p, v, tau = (data.draw(st.floats(*bounds(r, f)), label=f) for f in ("p", "v", "t"))
    frame = pack_reply(motor_id, p, v, tau, r, "damiao", code=code, temperatures=temps)
    assert len(frame) == 8
    rep = unpack_reply(frame, r, "damiao")
    assert rep.motor_id == motor_id & 0xF and rep.code == code & 0xF
    assert rep.temperatures == tuple(float(min(max(int(t), 0), 255)) for t in temps)
    for field, x, y in (("p", p, rep.p), ("v", v, rep.v), ("t", tau, rep.tau)):
        assert_truncated_round_trip(x, y, *bounds(r, field), BITS[field])


@fast(200)
@given(r=ranges_st, data=st.data(), dlc=st.sampled_from([6, 7, 8]), motor_id=st.integers(0, 0x7FF),
       code=st.integers(0, 0x1FF), temp=st.floats(-1e6, 1e6), volts=st.floats(-10, 60))
def test_classic_reply_round_trip(r, data, dlc, motor_id, code, temp, volts):
    p, v, tau = (data.draw(st.floats(*bounds(r, f)), label=f) for f in ("p", "v", "t"))
    frame = pack_reply(motor_id, p, v, tau, r, "classic", code=code, temperatures=(temp,), dlc=dlc, bus_voltage=volts)
    assert len(frame) == dlc
    rep = unpack_reply(frame, r, "classic")
    assert rep.motor_id == motor_id & 0xFF
    if dlc == 8:
        assert rep.code == code & 0xFF and rep.temperatures == (float(min(max(int(temp), 0), 255)),)
    else:
        assert rep.code == 0 and rep.temperatures == ()
    if dlc == 7:  # 8 bits over 0..40 V: within half a step, clamped to the range
        assert abs(rep.bus_voltage - min(max(volts, 0.0), 40.0)) <= 20 / 255 + 1e-9
    else:
        assert rep.bus_voltage is None
    for field, x, y in (("p", p, rep.p), ("v", v, rep.v), ("t", tau, rep.tau)):
        assert_truncated_round_trip(x, y, *bounds(r, field), BITS[field])


# ------------------------------------------------------------------------------- 2. MIT clamping

# An encoder bug (see test_mit_above_range_reaches_the_top_code): with these ranges x >= max encodes to
# 2^bits - 2, not 2^bits - 1. Pinned so every run of the clamp tests goes through such a range.
SHORT_TOP = (Ranges(3.14159, 30.0, 6.2832), "t", 1e9)  # t: 12 bit, 1e9 → 4094
SHORT_TOP_P = (Ranges(3.14159, 30.0, 10.0), "p", math.inf)  # p: 16 bit, inf → 65534


@fast(300)
@given(case=beyond_range("low"))
@example(case=(mit.DM_J4310, "t", -math.inf))
@example(case=(mit.DM_J4310, "p", -1e9))
@example(case=(mit.DM_J4310, "kp", -1e9))
def test_mit_below_range_clamps_to_code_zero(case):
    r, field, x = case
    lo, hi = bounds(r, field)
    code = command_codes(pack_command(*command_with(field, x), r))[field]
    assert code == 0  # clamped to the low end, never wrapped to a high code
    y = unpack_command(pack_command(*command_with(field, x), r), r)[FIELD_NAMES.index(field)]
    assert y == pytest.approx(lo, abs=tiny(lo, hi))
    if lo < 0:
        assert y < 0  # same sign as the input
    else:  # kp, kd: anything negative means 0
        assert y == 0.0


@fast(300)
@given(case=beyond_range("high"))
@example(case=(mit.DM_J4310, "t", math.inf))
@example(case=(mit.DM_J4310, "p", 1e9))
@example(case=SHORT_TOP)
@example(case=SHORT_TOP_P)
def test_mit_above_range_saturates_high_and_never_wraps(case):
    """The safety half of clamping: x >= max encodes to a top code, decodes within one LSB of max, with
    the input's sign. (That it is exactly 2^bits - 1 is the next, xfail'd test.)"""
    r, field, x = case
    lo, hi = bounds(r, field)
    top = (1 << BITS[field]) - 1
    frame = pack_command(*command_with(field, x), r)
    assert command_codes(frame)[field] >= top - 1
    y = unpack_command(frame, r)[FIELD_NAMES.index(field)]
    assert y > 0
    assert hi - lsb(lo, hi, BITS[field]) - tiny(lo, hi) <= y <= hi + tiny(lo, hi)


@fast(300)
@given(case=beyond_range("high"))
@example(case=SHORT_TOP)
@example(case=SHORT_TOP_P)
def test_mit_above_range_reaches_the_top_code(case):
    r, field, x = case
    top = (1 << BITS[field]) - 1
    assert command_codes(pack_command(*command_with(field, x), r))[field] == top


@fast(300)
@given(r=ranges_st, field=st.sampled_from(["p", "v", "t"]), sign=st.sampled_from([1, -1]), data=st.data(),
       variant=st.sampled_from(mit.VARIANTS))
@example(r=mit.DM_J4310, field="p", sign=-1, data=None, variant="damiao")
def test_mit_reply_beyond_range_clamps_with_its_sign(r, field, sign, data, variant):
    """The emulated motor's reply encoder: a state beyond the motor's range reads back as that end of it."""
    lo, hi = bounds(r, field)
    beyond = hi if data is None else data.draw(st.one_of(st.floats(min_value=hi), st.sampled_from([1e9, math.inf])))
    pvt = {"p": 0.0, "v": 0.0, "t": 0.0, field: sign * beyond}
    rep = unpack_reply(pack_reply(3, pvt["p"], pvt["v"], pvt["t"], r, variant), r, variant)
    y = {"p": rep.p, "v": rep.v, "t": rep.tau}[field]
    end = hi if sign > 0 else lo
    assert abs(y - end) <= tiny(lo, hi) and math.copysign(1, y) == sign


@pytest.mark.parametrize("field", FIELD_NAMES)
def test_mit_nan_is_refused(field):
    with pytest.raises(ValueError, match="NaN"):
        pack_command(*command_with(field, math.nan), mit.DM_J4310)
    with pytest.raises(ValueError, match="NaN"):
        float_to_uint(math.nan, -1.0, 1.0, BITS[field])


@pytest.mark.parametrize("params", [DAMIAO, CLASSIC], ids=["damiao", "classic"])
@fast(150)
@given(tau=st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=N, max_size=N),
       bad_joint=st.integers(0, N - 1), bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_mit_cycle_refuses_non_finite_torque(params, tau, bad_joint, bad):
    drv = mit.MitDriver(params, N)
    tau[bad_joint] = bad
    with pytest.raises(SafetyFault, match=f"joint\\(s\\) \\[{bad_joint + 1}"):
        drv.cycle(np.array(tau))


@fast(150)
@given(tau=st.lists(st.one_of(st.floats(-1e300, 1e300), st.sampled_from([1e9, -1e9, 10.0, -10.0])),
                    min_size=N, max_size=N),
       direction=st.lists(st.sampled_from([1, -1]), min_size=N, max_size=N))
def test_mit_cycle_clamps_every_finite_torque_with_its_sign(tau, direction):
    drv = mit.MitDriver(dict(DAMIAO, direction=direction), N)
    r = drv.config.ranges[0]
    frames = drv.cycle(np.array(tau)).frames
    assert [f.arbitration_id for f in frames] == CMD_IDS
    for j, f in enumerate(frames):
        codes = command_codes(bytes(f.data))
        assert (codes["kp"], codes["kd"]) == (0, 0)  # pure torque
        t_motor = direction[j] * tau[j]
        t_back = unpack_command(bytes(f.data), r)[4]
        if abs(t_motor) >= r.t_max:
            assert codes["t"] == (4095 if t_motor > 0 else 0)  # ±10 N·m is one of the exact ranges
        else:
            assert_truncated_round_trip(t_motor, t_back, -r.t_max, r.t_max, 12)
        if abs(t_motor) > 2 * lsb(-r.t_max, r.t_max, 12):  # near 0 the truncated code may cross zero
            assert math.copysign(1, t_back) == math.copysign(1, t_motor)


# -------------------------------------------------------------------------- 1./2. CiA 402 torque


def cia_driver(**over) -> cia402.Cia402Driver:
    return cia402.Cia402Driver(dict(CIA, **over), N)


def tpdo1(nid: int, sw: int, pos: int, permille: int) -> can.Message:
    data = struct.pack("<Hlh", sw, pos, permille)
    return can.Message(arbitration_id=0x180 + nid, data=data, is_extended_id=False, dlc=8)


@st.composite
def torques_within_the_clamp(draw):
    rated, max_permille = draw(st.integers(1, 10_000_000)), draw(st.integers(1, I16_MAX))
    limit_nm = max_permille * rated / 1e6
    return rated, max_permille, draw(st.floats(-limit_nm, limit_nm))


@fast(300)
@given(case=torques_within_the_clamp())
@example(case=(RATED, 1000, 10.0))  # the limit
@example(case=(RATED, 1000, -10.0))
@example(case=(RATED, 1000, 0.005))  # exactly half a ‰: round half to even → 0
@example(case=(RATED, 1000, 0.015))  # 1.5 ‰ → 2
def test_torque_to_permille_round_trip_within_half_a_permille(case):
    """torque_to_permille rounds (Python round, half to even): back-conversion is within 0.5 ‰ of rated."""
    rated, max_permille, tau = case
    p = cia402.torque_to_permille(tau, rated, max_permille)
    assert isinstance(p, int) and -max_permille <= p <= max_permille
    assert abs(p * rated / 1e6 - tau) <= 0.5 * rated / 1e6 * (1 + 1e-9)


@fast(150)
@given(data=st.data(), max_permille=st.integers(1, I16_MAX),
       direction=st.lists(st.sampled_from([1, -1]), min_size=N, max_size=N))
def test_cia402_cycle_then_decode_round_trip(data, max_permille, direction):
    """cycle(τ) → RPDO1 ‰ → a TPDO1 reporting that ‰ → decode: τ within 0.5 ‰ of rated, direction undone."""
    drv = cia_driver(max_torque_permille=max_permille, direction=direction)
    limit_nm = max_permille * RATED / 1e6
    tau = data.draw(st.lists(st.floats(-limit_nm, limit_nm), min_size=N, max_size=N), label="tau")
    frames = drv.cycle(np.array(tau)).frames
    assert [f.arbitration_id for f in frames] == [0x200 + nid for nid in NODES] + [0x080]
    assert len(frames[-1].data) == 0  # SYNC
    for j, f in enumerate(frames[:-1]):
        cw, p = struct.unpack("<Hh", bytes(f.data))
        assert cw == 0x0F and abs(p) <= max_permille
        joint, state = drv.decode(tpdo1(NODES[j], 0x0237, 0, p))
        assert joint == j
        assert abs(state.tau - tau[j]) <= 0.5 * RATED / 1e6 * (1 + 1e-9)


@fast(300)
@given(max_permille=st.integers(1, I16_MAX), rated=st.integers(1, 10_000_000), sign=st.sampled_from([1, -1]),
       data=st.data())
def test_torque_beyond_the_limit_clamps_with_its_sign(max_permille, rated, sign, data):
    limit_nm = max_permille * rated / 1e6  # ≤ 327 670 N·m, so 1e9 and 1e308 are beyond it
    magnitude = data.draw(st.one_of(st.floats(min_value=limit_nm, allow_infinity=False),
                                    st.sampled_from([1e9, 1e308, 1.7976931348623157e308])), label="|tau|")
    tau = sign * magnitude
    p = cia402.torque_to_permille(tau, rated, max_permille)
    assert p == sign * max_permille and I16_MIN <= p <= I16_MAX
    assert math.copysign(1, p * rated / 1e6) == sign


@fast(150)
@given(tau=st.lists(st.floats(-1e300, 1e300), min_size=N, max_size=N), max_permille=st.integers(1, I16_MAX),
       direction=st.lists(st.sampled_from([1, -1]), min_size=N, max_size=N))
@example(tau=[1e9, -1e9, 1e308, -1e308, 0.0, 1.0], max_permille=I16_MAX, direction=[1, -1, 1, -1, 1, 1])
def test_cia402_cycle_never_wraps(tau, max_permille, direction):
    drv = cia_driver(max_torque_permille=max_permille, direction=direction)
    for j, f in enumerate(drv.cycle(np.array(tau)).frames[:-1]):
        _, p = struct.unpack("<Hh", bytes(f.data))
        want = direction[j] * tau[j] * 1000 / (RATED / 1000)
        assert abs(p) <= max_permille
        if abs(want) >= max_permille:
            assert p == math.copysign(max_permille, want)
        elif abs(want) > 0.5:
            assert math.copysign(1, p) == math.copysign(1, want)


@fast(100)
@given(tau=st.lists(st.floats(-10, 10), min_size=N, max_size=N), bad_joint=st.integers(0, N - 1),
       bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_cia402_non_finite_torque_is_refused(tau, bad_joint, bad):
    with pytest.raises(ValueError, match="non-finite"):
        cia402.torque_to_permille(bad, RATED, 1000)
    tau[bad_joint] = bad
    with pytest.raises(SafetyFault, match=f"joint\\(s\\) \\[{bad_joint + 1}"):
        cia_driver().cycle(np.array(tau))


@fast(200)
@given(cw=st.integers(-(1 << 40), 1 << 40), torque=st.integers(-(1 << 40), 1 << 40))
def test_pack_rpdo1_masks_controlword_and_clamps_torque_to_i16(cw, torque):
    got_cw, got_t = struct.unpack("<Hh", cia402.pack_rpdo1(cw, torque))
    assert got_cw == cw & 0xFFFF
    assert got_t == min(max(torque, I16_MIN), I16_MAX)


# ---------------------------------------------------------------------- CiA 402 position, velocity


@fast(300)
@given(counts=st.integers(I32_MIN, I32_MAX), direction=st.sampled_from([1, -1]), offset=st.floats(-10, 10),
       cpr=st.one_of(st.just(CPR), st.floats(1, 1e6)), permille=st.integers(I16_MIN, I16_MAX))
def test_cia402_counts_decode_and_re_encode_exactly(counts, direction, offset, cpr, permille):
    """TPDO1 counts → q (direction, offset) → the emulated drive's counts again: the same integer; and the
    torque actual ‰ likewise."""
    params = dict(CIA, counts_per_rad=cpr, direction=direction, offset=offset)
    drv, dev = cia402.Cia402Driver(params, N), cia402.Cia402Device(params, N)
    joint, state = drv.decode(tpdo1(NODES[2], 0x0237, counts, permille))
    assert joint == 2
    assert state.q == pytest.approx(direction * counts / cpr + offset)
    pos, _, torque = dev._drive_units(2, state.q, 0.0, state.tau)  # the emulator's encoder of 0x6064/0x6077
    assert pos == counts and torque == permille


@fast(300)
@given(direction=st.sampled_from([1, -1]), offset=st.floats(-10, 10), cpr=st.one_of(st.just(CPR), st.floats(1, 1e6)),
       frac=st.floats(-0.999, 0.999))
def test_cia402_position_round_trip_within_half_a_count(direction, offset, cpr, frac):
    """q → counts (rounded, in the emulator) → q: within half a count, i.e. 0.5/counts_per_rad."""
    params = dict(CIA, counts_per_rad=cpr, direction=direction, offset=offset)
    drv, dev = cia402.Cia402Driver(params, N), cia402.Cia402Device(params, N)
    q = offset + frac * I32_MAX / cpr
    pos, _, _ = dev._drive_units(0, q, 0.0, 0.0)
    _, state = drv.decode(tpdo1(NODES[0], 0x0237, pos, 0))
    assert abs(state.q - q) <= 0.5 / cpr + 1e-12 * (abs(q) + 1)


@fast(200)
@given(counts=st.integers(I32_MIN, I32_MAX), direction=st.sampled_from([1, -1]), cprs=st.floats(1, 1e6),
       permille=st.integers(I16_MIN, I16_MAX))
def test_cia402_velocity_pdo_round_trip(counts, direction, cprs, permille):
    params = dict(CIA, velocity_pdo=True, counts_per_rad_per_s=cprs, direction=direction)
    drv, dev = cia402.Cia402Driver(params, N), cia402.Cia402Device(params, N)
    assert drv.decode(tpdo1(NODES[5], 0x0237, 0, permille)) is None  # waits for TPDO2
    msg = can.Message(arbitration_id=0x280 + NODES[5], data=struct.pack("<l", counts), is_extended_id=False, dlc=4)
    joint, state = drv.decode(msg)
    assert joint == 5 and state.v == pytest.approx(direction * counts / cprs)
    assert dev._drive_units(5, 0.0, state.v, 0.0)[1] == counts


@fast(300)
@given(x=st.one_of(st.floats(allow_nan=False), st.sampled_from([1e300, -1e300, math.inf, -math.inf])),
       direction=st.sampled_from([1, -1]), field=st.sampled_from(["q", "v", "tau"]))
@example(x=math.nan, direction=1, field="q")
def test_cia402_device_units_clamp_to_their_types_and_never_wrap(x, direction, field):
    """The emulated drive's 0x6064/0x606C/0x6077 encoders: any value fits its integer type, with its sign,
    saturating at the type's ends; NaN reads as 0."""
    params = dict(CIA, velocity_pdo=True, counts_per_rad_per_s=1000.0, direction=direction)
    dev = cia402.Cia402Device(params, N)
    q, v, tau = (x if f == field else 0.0 for f in ("q", "v", "tau"))
    pos, vel, torque = dev._drive_units(0, q, v, tau)
    code, (lo, hi) = {"q": (pos, (I32_MIN, I32_MAX)), "v": (vel, (I32_MIN, I32_MAX)),
                      "tau": (torque, (I16_MIN, I16_MAX))}[field]
    assert lo <= code <= hi and isinstance(code, int)
    scale = {"q": CPR, "v": 1000.0, "tau": 1e6 / RATED}[field]
    want = direction * x * scale if not math.isnan(x) else 0.0
    if math.isnan(x):
        assert code == 0
    elif abs(want) > hi + 1:
        assert code == (hi if want > 0 else lo)
    elif abs(want) > 0.5:
        assert math.copysign(1, code) == math.copysign(1, want)


# ---------------------------------------------------------------------- CiA 402 statusword, EMCY


@fast(300)
@given(sw=st.integers(0, 0xFFFF), joint=st.integers(0, N - 1))
def test_cia402_statusword_fault_follows_the_fault_bit(sw, joint):
    _, state = cia_driver().decode(tpdo1(NODES[joint], sw, 0, 0))
    assert state.status == sw
    assert (state.fault is not None) == bool(sw & 0x0008)
    assert cia402.state_of(sw) in set(State402.SW_MASK) | {cia402.UNKNOWN}
    if sw & 0x0008:  # fault bit → FAULT or FAULT REACTION ACTIVE, never OPERATION ENABLED
        assert cia402.state_of(sw) in (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE, cia402.UNKNOWN)


@fast(300)
@given(code=st.integers(0, 0xFFFF), register=st.integers(0, 0xFF), tail=st.binary(max_size=5),
       joint=st.integers(0, N - 1))
def test_cia402_emcy_decodes_to_a_fault_or_none(code, register, tail, joint):
    data = struct.pack("<HB", code, register) + tail
    msg = can.Message(arbitration_id=0x080 + NODES[joint], data=data, is_extended_id=False, dlc=len(data))
    result = cia_driver().decode(msg)
    if code & 0xFF00 == 0:
        assert result is None  # error reset / no error
        return
    j, state = result
    assert j == joint and state.status == 0x0008 and f"0x{code:04X}" in state.fault
    assert math.isnan(state.q) and math.isnan(state.v) and math.isnan(state.tau)


# ------------------------------------------------------------- 3. random frames never crash decoders


def mixed_ids(own: list[int]) -> st.SearchStrategy[int]:
    """Mostly the arm's own IDs, then any 11-bit ID."""
    return st.one_of(st.sampled_from(own), st.sampled_from(own), st.integers(0, 0x7FF))


@st.composite
def random_frames(draw, ids: st.SearchStrategy[int]):
    extended = draw(st.sampled_from((False, False, False, False, True)))
    aid = draw(st.integers(0, 0x1FFFFFFF)) if extended and draw(st.booleans()) else draw(ids)
    data = draw(st.binary(max_size=8))
    dlc = draw(st.one_of(st.just(len(data)), st.integers(0, 8)))
    return can.Message(arbitration_id=aid, data=data, dlc=dlc, is_extended_id=extended,
                       is_remote_frame=draw(st.sampled_from((False,) * 7 + (True,))),
                       is_error_frame=draw(st.sampled_from((False,) * 7 + (True,))))


@st.composite
def plausible_mit_replies(draw, variant: str, dlc: int, master_id: int):
    """Frames on a joint's reply ID whose first byte routes to that joint, so decoding gets past routing."""
    j = draw(st.integers(0, N - 1))
    if variant == "damiao":
        head, aid = draw(st.integers(0, 15)) << 4 | CMD_IDS[j] & 0xF, MST_IDS[j]
    else:
        head, aid = CMD_IDS[j], master_id
    data = bytes((head,)) + draw(st.binary(min_size=dlc - 1, max_size=dlc - 1))
    return can.Message(arbitration_id=aid, data=data, dlc=dlc, is_extended_id=False)


def check_decoded(result, n: int) -> None:
    if result is None:
        return
    joint, state = result
    assert isinstance(joint, int) and 0 <= joint < n
    assert isinstance(state, JointState)
    for x in (state.q, state.v, state.tau):
        assert isinstance(x, float) and (math.isfinite(x) or math.isnan(x))
    assert isinstance(state.status, int)
    assert state.fault is None or isinstance(state.fault, str)
    assert all(isinstance(t, float) and math.isfinite(t) for t in state.temperatures)


def decode_all(drv, msgs) -> None:
    for msg in msgs:
        try:
            result = drv.decode(msg)
        except DecodeError:
            continue  # the typed error is allowed; anything else fails the test
        check_decoded(result, N)


# name: (params, the IDs to hit often, variant, reply DLC, master ID)
MIT_VARIANTS = {
    "damiao": (DAMIAO, MST_IDS + CMD_IDS + [mit.DAMIAO_REGISTER_ID], "damiao", 8, 0),
    "classic8": (CLASSIC, [0] + CMD_IDS, "classic", 8, 0),
    "classic6": (dict(CLASSIC, reply_dlc=6, master_id=0x100, direction=-1, offset=0.3), [0x100, 0] + CMD_IDS,
                 "classic", 6, 0x100),
}


@pytest.mark.parametrize("variant", MIT_VARIANTS)
@pytest.mark.parametrize("running", [False, True])
@fast(100)
@given(data=st.data())
def test_mit_decode_never_crashes(variant, running, data):
    params, ids, kind, dlc, master_id = MIT_VARIANTS[variant]
    drv = mit.MitDriver(params, N)
    drv._running = running  # as after bring_up: a disabled Damiao motor then decodes as a fault
    frames = st.one_of(random_frames(mixed_ids(ids)), plausible_mit_replies(kind, dlc, master_id))
    decode_all(drv, data.draw(st.lists(frames, max_size=20), label="frames"))


@fast(200)
@given(data=st.binary(max_size=16), variant=st.sampled_from(mit.VARIANTS), r=ranges_st)
def test_mit_unpack_reply_rejects_wrong_lengths_with_a_typed_error(data, variant, r):
    allowed = (8,) if variant == "damiao" else (6, 7, 8)
    if len(data) in allowed:
        rep = unpack_reply(data, r, variant)
        assert -r.p_max <= rep.p <= r.p_max and -r.v_max <= rep.v <= r.v_max and -r.t_max <= rep.tau <= r.t_max
    else:
        with pytest.raises(DecodeError):
            unpack_reply(data, r, variant)
    if len(data) != 8:
        with pytest.raises(DecodeError):
            unpack_command(data, r)


@fast(200)
@given(data=st.binary(max_size=16))
def test_cia402_unpackers_reject_wrong_lengths_with_a_typed_error(data):
    for fn, ok in ((cia402.unpack_tpdo1, len(data) == 8), (cia402.unpack_tpdo2, len(data) == 4),
                   (cia402.unpack_emcy, len(data) >= 3)):
        if ok:
            fn(data)
        else:
            with pytest.raises(DecodeError):
                fn(data)


CIA_OWN_IDS = [base + nid for nid in NODES for base in (0x180, 0x280, 0x080)] + [0x580 + NODES[0], 0x700 + 1]


@pytest.mark.parametrize("velocity_pdo", [False, True])
@pytest.mark.parametrize("running", [False, True])
@fast(100)
@given(data=st.data())
def test_cia402_decode_never_crashes(velocity_pdo, running, data):
    extra = {"velocity_pdo": True, "counts_per_rad_per_s": 1000.0, "direction": -1} if velocity_pdo else {}
    drv = cia_driver(**extra)
    drv._running = running  # as after bring_up: any state but OPERATION ENABLED decodes as a fault
    steps = data.draw(st.lists(st.one_of(random_frames(mixed_ids(CIA_OWN_IDS)), st.just("cycle")), max_size=25),
                      label="frames")
    for step in steps:
        if step == "cycle":  # a new cycle forgets a pending TPDO1
            assert len(drv.cycle(np.zeros(N)).frames) == N + 1
        else:
            decode_all(drv, [step])


# ----------------------------------------------------------- 4. the MIT emulator never crashes either


class FakeArm:
    """The EmulatedArm protocol, recording what the device does to it."""

    def __init__(self, states, faults, t_max: float):
        self.states, self.faults, self.t_max = list(states), dict(faults), t_max
        self.on = [False] * len(self.states)
        self.torques: list[tuple[int, float]] = []

    def state(self, j):
        return self.states[j]

    def set_torque(self, j, tau):
        assert isinstance(j, int) and 0 <= j < len(self.states)
        assert math.isfinite(tau) and abs(tau) <= self.t_max  # the device clamps to ±t_max
        self.torques.append((j, tau))

    def set_enabled(self, j, enabled):
        self.on[j] = bool(enabled)

    def enabled(self, j):
        return self.on[j]

    def zero_position(self, j):
        q, v, tau = self.states[j]
        self.states[j] = (0.0, v, tau)

    def fault(self, j):
        return self.faults.get(j)

    def clear_fault(self, j):
        self.faults.pop(j, None)


@st.composite
def device_frames(draw, variant: str):
    """Random frames, special frames FF×7+code, and (Damiao) refresh requests, on command IDs mostly."""
    ids = CMD_IDS + ([mit.DAMIAO_REGISTER_ID] if variant == "damiao" else [0])
    kind = draw(st.sampled_from(["random", "special", "command", "refresh"]))
    if kind == "random":
        return draw(random_frames(mixed_ids(ids)))
    aid = draw(st.sampled_from(CMD_IDS))
    if kind == "special":
        data = mit.SPECIAL_PREFIX + bytes((draw(st.one_of(st.sampled_from([0xFB, 0xFC, 0xFD, 0xFE]),
                                                          st.integers(0, 255))),))
    elif kind == "command":
        data = draw(st.binary(min_size=8, max_size=8))
    else:
        cid = draw(st.one_of(st.sampled_from(CMD_IDS), st.integers(0, 0xFFFF)))
        cmd = draw(st.sampled_from([mit.DAMIAO_REFRESH, 0x33]))
        aid, data = mit.DAMIAO_REGISTER_ID, bytes((cid & 0xFF, cid >> 8, cmd)) + bytes(5)
    return can.Message(arbitration_id=aid, data=data, dlc=len(data), is_extended_id=False)


MIT_DEVICE_PARAMS = {
    "damiao": DAMIAO,
    "classic8": dict(CLASSIC, direction=[1, -1, 1, -1, 1, -1], offset=0.2),
    "classic6": dict(CLASSIC, reply_dlc=6),
}


@pytest.mark.parametrize("variant", MIT_DEVICE_PARAMS)
@fast(100)
@given(data=st.data())
def test_mit_device_never_crashes_and_its_replies_decode(variant, data):
    params = MIT_DEVICE_PARAMS[variant]
    dev, drv = mit.MitDevice(params, N), mit.MitDriver(params, N)
    state = st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))  # beyond ±max too
    arm = FakeArm(data.draw(st.lists(state, min_size=N, max_size=N), label="states"),
                  data.draw(st.dictionaries(st.integers(0, N - 1), st.sampled_from(["overcurrent", "encoder", "?"])),
                            label="faults"), t_max=params["t_max"])
    arm.on = data.draw(st.lists(st.booleans(), min_size=N, max_size=N), label="enabled")
    msgs = data.draw(st.lists(device_frames(params["variant"]), max_size=20), label="frames")
    for msg in msgs:
        replies = dev.handle(msg, arm)
        assert isinstance(replies, list) and len(replies) <= 1
        for reply in replies:
            assert isinstance(reply, can.Message)
            # what the emulated motor sends, the host reads: same joint, no DecodeError
            joint, state_ = drv.decode(reply)
            check_decoded((joint, state_), N)
            if msg.arbitration_id in CMD_IDS:
                assert joint == CMD_IDS.index(msg.arbitration_id)


@fast(200)
@given(ranges=st.lists(ranges_st, min_size=1, max_size=8), data=st.data())
def test_a_cycles_torque_commands_in_one_call_are_torque_commands_frames(ranges, data):
    """mit_burst.torque_commands (the host's cycle, compiled) against torque_command motor by motor, for
    any finite torques, beyond either end of the range too."""
    taus = data.draw(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=len(ranges),
                              max_size=len(ranges)))
    heads = np.frombuffer(b"".join(mit.torque_command_head(r).ljust(8, b"\0") for r in ranges), np.uint8)
    out = np.empty((len(ranges), 8), np.uint8)
    mit_burst.torque_commands(np.array(taus), np.array([r.t_max for r in ranges]), heads.reshape(-1, 8), out)
    assert [bytes(row) for row in out] == [mit.torque_command(mit.torque_command_head(r), t, r)
                                          for r, t in zip(ranges, taus, strict=True)]
