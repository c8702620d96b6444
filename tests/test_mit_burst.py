"""The emulated MIT motors' burst path (MitDevice.handle_burst, one kernel call for a cycle's commands)
against the frame-by-frame path it stands in for (MitDevice.handle): the same replies byte for byte, the
same torques bit for bit, the same motors' watchdogs fed; and the cases it must leave to handle."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np
import pytest
from hilctl_drivers.mit import MitDevice
from hilctl_drivers.mit_codec import DISABLE, ENABLE, SPECIAL_PREFIX, pack_command, refresh_request
from hypothesis import given, settings
from hypothesis import strategies as st

from hilctl.emulator import EmulatedArm, EmulatorServer, InjectedFaults

N = 6
CMD_IDS = [0x01, 0x02, 0x03, 0x04, 0x05, 0x06]


def params(variant: str, dlc: int, p_max, v_max, t_max, kp_max, kd_max, direction, offset) -> dict:
    common = {"variant": variant, "command_ids": CMD_IDS, "p_max": p_max, "v_max": v_max, "t_max": t_max,
              "kp_max": kp_max, "kd_max": kd_max, "direction": direction, "offset": offset}
    if variant == "damiao":
        return {**common, "reply_ids": [0x11, 0x12, 0x13, 0x14, 0x15, 0x16]}
    return {**common, "reply_dlc": dlc}


def arm_with(q, v, tau, enabled, faults: InjectedFaults | None = None) -> EmulatedArm:
    """An EmulatedArm over a stand-in plant holding just the state (no physics runs here)."""
    plant = SimpleNamespace(q=np.array(q, float), v=np.array(v, float), dt=1e-3)
    arm = EmulatedArm(plant, faults=faults, clock=lambda: 5.0)
    arm._tau[:] = tau
    arm._enabled[:] = enabled
    return arm


def message(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


def booted(device: MitDevice, arm: EmulatedArm) -> MitDevice:
    """The device past its first frame (a Damiao motor's factory watchdog is set on it): a frame no motor
    answers."""
    assert device.handle(message(0x600, bytes(8)), arm) == []
    return device


per_joint = st.lists(st.floats(1.0, 100.0), min_size=N, max_size=N)
state = st.lists(st.floats(-150.0, 150.0), min_size=N, max_size=N)  # beyond the ranges too: the clamps


@st.composite
def bursts(draw):
    variant = draw(st.sampled_from(["damiao", "classic"]))
    dlc = draw(st.sampled_from([6, 7, 8]))
    p = params(variant, dlc, draw(per_joint), draw(per_joint), draw(per_joint), draw(per_joint), draw(per_joint),
               draw(st.lists(st.sampled_from([1, -1]), min_size=N, max_size=N)),
               draw(st.lists(st.floats(-3.0, 3.0), min_size=N, max_size=N)))
    arm_state = (draw(state), draw(state), draw(state), draw(st.lists(st.booleans(), min_size=N, max_size=N)))
    joints = draw(st.permutations(range(N)))[:draw(st.integers(2, N))]
    payloads = [draw(st.binary(min_size=8, max_size=8).filter(lambda b: b[:7] != SPECIAL_PREFIX)) for _ in joints]
    return p, arm_state, [message(CMD_IDS[j], data) for j, data in zip(joints, payloads, strict=True)]


def frames_of(replies) -> list[tuple[int, bytes, bool]]:
    return [(r.arbitration_id, bytes(r.data), r.is_extended_id) for r in replies]


@settings(max_examples=300, deadline=None)
@given(bursts())
def test_a_burst_is_answered_and_applied_exactly_as_frame_by_frame(case):
    p, arm_state, msgs = case
    one_by_one, at_once = arm_with(*arm_state), arm_with(*arm_state)
    device_a, device_b = booted(MitDevice(p, N), one_by_one), booted(MitDevice(p, N), at_once)
    expected = [r for m in msgs for r in device_a.handle(m, one_by_one)]
    got = device_b.handle_burst(msgs, at_once)
    assert got is not None, "an ordinary burst must take the fast form"
    assert frames_of(got) == frames_of(expected)
    assert one_by_one._tau.tobytes() == at_once._tau.tobytes()  # bit for bit
    fed = np.isfinite(one_by_one._last_command)
    assert np.array_equal(fed, np.isfinite(at_once._last_command)) and fed.sum() == len(msgs)


def ordinary(arm_state=None, faults=None):
    p = params("damiao", 8, 12.5, 30.0, 10.0, 500.0, 5.0, 1, 0.0)
    arm = arm_with(*(arm_state or ([0.1] * N, [0.0] * N, [0.0] * N, [True] * N)), faults=faults)
    device = booted(MitDevice(p, N), arm)
    msgs = [message(cid, pack_command(0.0, 0.0, 10.0, 1.0, 0.5, device.config.ranges[j]))
            for j, cid in enumerate(CMD_IDS)]
    return device, arm, msgs


def test_an_ordinary_burst_takes_the_fast_form():
    device, arm, msgs = ordinary()
    assert len(device.handle_burst(msgs, arm)) == N


@pytest.mark.parametrize("change", ["special", "repeated joint", "register frame", "extended id", "short frame",
                                    "motor fault", "watchdog trip", "nan state", "not in MIT mode"])
def test_what_the_burst_leaves_to_frame_by_frame(change):
    """Each case where the fast form would differ from handle (or not know): None, nothing applied."""
    faults = InjectedFaults(motor_fault={2: (0.0, "overcurrent")}) if change == "motor fault" else None
    q = [float("nan")] + [0.1] * (N - 1) if change == "nan state" else [0.1] * N
    device, arm, msgs = ordinary(([*q], [0.0] * N, [0.0] * N, [True] * N), faults)
    if change == "special":
        msgs[3] = message(CMD_IDS[3], SPECIAL_PREFIX + bytes((DISABLE,)))
    elif change == "repeated joint":
        msgs[3] = msgs[2]
    elif change == "register frame":
        msgs[3] = message(0x7FF, refresh_request(CMD_IDS[3]))
    elif change == "extended id":
        msgs[3] = can.Message(arbitration_id=CMD_IDS[3], data=msgs[3].data, is_extended_id=True)
    elif change == "short frame":
        msgs[3] = message(CMD_IDS[3], bytes(msgs[3].data[:7]))
    elif change == "watchdog trip":
        arm._trips.add(4)
    elif change == "not in MIT mode":
        from hilctl_drivers import damiao

        device.bank.regs[1][damiao.CTRL_MODE] = damiao.MODE_MIT + 1
        device._motors[1], device._burst = None, None
    before = arm._tau.copy(), arm._last_command.copy()
    assert device.handle_burst(msgs, arm) is None
    assert np.array_equal(arm._tau, before[0]) and np.array_equal(arm._last_command, before[1])


def test_the_server_answers_a_burst_it_cannot_take_at_once_frame_by_frame():
    """An enable among the commands: EmulatorServer.receive_burst hands the whole burst to handle, which
    enables the motor and answers every frame."""
    device, arm, msgs = ordinary(([0.1] * N, [0.0] * N, [0.0] * N, [False] * N))
    sent = []
    server = EmulatorServer(device, arm, None, sent.append)
    server.receive_burst([message(CMD_IDS[0], SPECIAL_PREFIX + bytes((ENABLE,))), *msgs[1:]])
    assert len(sent) == N and server.handled == N and server.errors == 0
    assert arm.enabled(0) and not arm.enabled(1)


def test_the_kernel_is_loaded_when_the_device_is_made_not_in_the_first_burst():
    """A fresh interpreter: making the device loads the one kernel signature a burst calls (read-only
    commands and templates), so the first cycle does not compile."""
    code = """
from hilctl_drivers import mit_burst
from tests.test_mit_burst import ordinary
assert not mit_burst.answer_burst.signatures
device, arm, msgs = ordinary()
loaded = list(mit_burst.answer_burst.signatures)
assert len(device.handle_burst(msgs, arm)) == 6
print(len(loaded), loaded == list(mit_burst.answer_burst.signatures))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          cwd=Path(__file__).parent.parent)
    assert proc.returncode == 0 and proc.stdout.split() == ["1", "True"], proc.stderr
