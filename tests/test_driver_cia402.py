"""CiA 402 (CST) driver: golden PDO frames, torque clamping, decoding (TPDO1, TPDO2, EMCY), parameter
validation, bus arithmetic; then host and emulated drives together on python-can's in-process virtual bus:
bring-up of six drives (SDO/PDO configuration checked in the LocalNodes), CiA 301 SYNC timing, fault
reset, shut-down and probe."""

from __future__ import annotations

import itertools
import math
import os
import queue
import struct
import time

import can
import canopen
import numpy as np
import pytest
from hilctl_drivers import cia402
from hilctl_drivers.cia402 import (
    FAULT,
    OPERATION_ENABLED,
    READY,
    SWITCH_ON_DISABLED,
    build_object_dictionary,
    interpolation_period,
    pack_rpdo1,
    state_of,
    torque_to_permille,
)

from hilctl.driver import DecodeError, Device, Driver, DriverError, JointState, MotorConfigMismatch, load
from hilctl.errors import SafetyFault

N = 6
NODES = [3, 4, 5, 6, 7, 8]  # not 1..6, so a node-ID is never mistaken for a joint number
_channels = itertools.count()


def params(**over) -> dict:
    p = {"node_ids": NODES, "counts_per_rad": 1000.0, "rated_torque_mNm": 1200}
    p.update(over)
    return p


def frame(arbitration_id: int, data: bytes | str, **kw) -> can.Message:
    data = bytes.fromhex(data) if isinstance(data, str) else data
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, dlc=len(data), **kw)


def u32(node: canopen.LocalNode, index: int, sub: int) -> int:
    return int.from_bytes(node.data_store[index][sub], "little")


# ------------------------------------------------------------------------------------------ golden


def test_golden_rpdo1_and_sync():
    drv = cia402.DRIVER(params(), N)
    tau = np.array([0.3, -0.3, 0.0, 1.2, -1.2, 0.0012])
    cycle = drv.cycle(tau)
    assert cycle.expected == N
    assert len(cycle.frames) == N + 1
    for msg, nid in zip(cycle.frames, NODES, strict=False):
        assert msg.arbitration_id == 0x200 + nid and not msg.is_extended_id and msg.dlc == 4
    data = [bytes(m.data) for m in cycle.frames[:N]]
    assert data[0] == bytes.fromhex("0F 00 FA 00")  # 0.3 N·m of 1.2 N·m rated = 250 ‰
    assert data[1] == bytes.fromhex("0F 00 06 FF")  # -250 ‰, two's complement
    assert data[2] == bytes.fromhex("0F 00 00 00")
    assert data[3] == bytes.fromhex("0F 00 E8 03")  # 1000 ‰
    assert data[4] == bytes.fromhex("0F 00 18 FC")  # -1000 ‰
    assert data[5] == bytes.fromhex("0F 00 01 00")  # 1 ‰
    sync = cycle.frames[-1]
    assert sync.arbitration_id == 0x080 and sync.dlc == 0 and bytes(sync.data) == b""


@pytest.mark.parametrize("period_s, expected", [
    (1e-3, (1, -3)), (1 / 400, (25, -4)), (1 / 500, (2, -3)), (1 / 250, (4, -3)), (0.5, (5, -1)), (0.01, (1, -2)),
    (1 / 300, (33, -4)),  # 3.333… ms: none exact, the nearest (3.3 ms; 3 ms and 333×10⁻⁵ do not fit or are farther)
    (1 / 1177, (85, -5)),  # 849.6 µs: 850 µs
])
def test_interpolation_period_0x60c2_is_the_nearest_u8_times_a_power_of_ten(period_s, expected):
    value, index = interpolation_period(period_s)
    assert (value, index) == expected and 1 <= value <= 255
    assert value * 10.0 ** index == pytest.approx(period_s, rel=0.011)


@pytest.mark.parametrize("period_s", [0.0, -1e-3, math.nan, math.inf, 1e-12, 1e6])
def test_interpolation_period_outside_0x60c2_is_refused(period_s):
    with pytest.raises(ValueError, match="interpolation period"):
        interpolation_period(period_s)


def test_interpolation_period_for_a_fixed_index():
    assert interpolation_period(1e-3, -3) == (1, -3) and interpolation_period(1 / 400, -3) == (3, -3)
    assert interpolation_period(1 / 400, -5) == (250, -5)
    with pytest.raises(ValueError, match=r"1 to 255 × 10\^-6 s"):
        interpolation_period(1 / 400, -6)  # 2500 µs


def test_direction_flips_the_command():
    drv = cia402.DRIVER(params(direction=[-1, 1, 1, 1, 1, 1]), N)
    assert bytes(drv.cycle(np.array([0.3, 0, 0, 0, 0, 0])).frames[0].data) == bytes.fromhex("0F 00 06 FF")


def test_torque_clamps_at_max_permille_and_never_wraps():
    drv = cia402.DRIVER(params(max_torque_permille=500), N)
    frames = drv.cycle(np.array([100.0, -100.0, 0.6, -0.6, 0.5999, 0.0])).frames
    got = [struct.unpack("<Hh", bytes(m.data))[1] for m in frames[:N]]
    assert got == [500, -500, 500, -500, 500, 0]

    wide = cia402.DRIVER(params(max_torque_permille=32767), N)
    frames = wide.cycle(np.array([1e12, -1e12, 39.32, -39.32, 39.3216, 0.0])).frames
    got = [struct.unpack("<Hh", bytes(m.data))[1] for m in frames[:N]]
    assert got == [32767, -32767, 32767, -32767, 32767, 0]  # I16 limits, no wrap to the other sign
    assert torque_to_permille(1e300, 1, 32767) == 32767
    assert torque_to_permille(-1e300, 1, 32767) == -32767
    assert pack_rpdo1(0x0F, 40000) == bytes.fromhex("0F 00 FF 7F")


def test_non_finite_or_misshapen_commands_never_reach_the_bus():
    drv = cia402.DRIVER(params(), N)
    with pytest.raises(SafetyFault, match=r"joint\(s\) \[3\]"):
        drv.cycle(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(SafetyFault):
        drv.cycle(np.array([0, 0, 0, 0, 0, np.inf]))
    with pytest.raises(ValueError, match="expected 6 joint torques"):
        drv.cycle(np.zeros(5))


def test_cycle_needs_the_rated_torque():
    p = params()
    del p["rated_torque_mNm"]
    drv = cia402.DRIVER(p, N)
    with pytest.raises(DriverError, match="rated_torque_mNm"):
        drv.cycle(np.zeros(N))


def test_decode_tpdo1():
    drv = cia402.DRIVER(params(direction=[-1] * N, offset=0.5), N)
    # statusword 0x1237, position -2000 increments, torque actual -125 ‰
    joint, state = drv.decode(frame(0x180 + NODES[2], "37 12 30 F8 FF FF 83 FF"))
    assert joint == 2
    assert state.status == 0x1237 and state_of(state.status) == OPERATION_ENABLED
    assert state.q == pytest.approx(-1 * (-2000 / 1000.0) + 0.5)
    assert state.tau == pytest.approx(-1 * (-125 / 1000.0) * 1.2)
    assert math.isnan(state.v)  # no velocity PDO: the host differentiates
    assert state.fault is None


def test_decode_faulted_statusword():
    drv = cia402.DRIVER(params(), N)
    _, state = drv.decode(frame(0x180 + NODES[0], "18 02 00 00 00 00 00 00"))
    assert state.status == 0x0218 and "node 3" in state.fault and "FAULT" in state.fault


def test_decode_emcy_as_a_fault():
    drv = cia402.DRIVER(params(), N)
    joint, state = drv.decode(frame(0x080 + NODES[4], "10 23 03 00 00 00 00 00"))
    assert joint == 4
    assert "0x2310" in state.fault and "node 7" in state.fault and "register 0x03" in state.fault
    assert state_of(state.status) == FAULT
    assert math.isnan(state.q) and math.isnan(state.tau)
    assert drv.decode(frame(0x080 + NODES[4], "00 00 00 00 00 00 00 00")) is None  # error reset: no fault


def test_decode_rejects_and_ignores():
    drv = cia402.DRIVER(params(), N)
    with pytest.raises(DecodeError, match="7 data bytes"):
        drv.decode(frame(0x180 + NODES[0], "37 12 00 00 00 00 00"))
    with pytest.raises(DecodeError, match="EMCY"):
        drv.decode(frame(0x080 + NODES[0], "10"))
    with pytest.raises(DecodeError, match="remote"):
        drv.decode(can.Message(arbitration_id=0x180 + NODES[0], is_remote_frame=True, is_extended_id=False))
    assert drv.decode(frame(0x180 + 99, "37 12 00 00 00 00 00 00")) is None  # another node
    assert drv.decode(frame(0x580 + NODES[0], "43 00 10 00 92 01 02 00")) is None  # SDO response
    assert drv.decode(frame(0x280 + NODES[0], "00 00 00 00")) is None  # TPDO2 without velocity_pdo
    ext = can.Message(arbitration_id=0x180 + NODES[0], data=bytes(8), is_extended_id=True)
    assert drv.decode(ext) is None


def test_velocity_pdo_merges_tpdo1_and_tpdo2():
    drv = cia402.DRIVER(params(velocity_pdo=True, counts_per_rad_per_s=2000.0, direction=-1), N)
    nid = NODES[1]
    assert drv.decode(frame(0x180 + nid, "37 12 E8 03 00 00 00 00")) is None  # waits for its TPDO2
    joint, state = drv.decode(frame(0x280 + nid, "D0 07 00 00"))  # 2000 units
    assert joint == 1 and state.v == pytest.approx(-1.0) and state.q == pytest.approx(-1.0)
    assert drv.decode(frame(0x280 + nid, "D0 07 00 00")) is None  # no TPDO1 of this cycle
    drv.decode(frame(0x180 + nid, "37 12 E8 03 00 00 00 00"))
    drv.cycle(np.zeros(N))  # a new cycle forgets the old TPDO1
    assert drv.decode(frame(0x280 + nid, "D0 07 00 00")) is None
    with pytest.raises(DecodeError, match="TPDO2"):
        drv.decode(frame(0x280 + nid, "D0 07 00"))


def test_bits_per_cycle_and_filters():
    assert cia402.DRIVER(params(), N).bits_per_cycle() == 6 * (95 + 135) + 55 == 1435
    vel = cia402.DRIVER(params(velocity_pdo=True, counts_per_rad_per_s=1.0), N)
    assert vel.bits_per_cycle() == 6 * (95 + 135 + 95) + 55 == 2005
    ids = {f["can_id"] for f in vel.reply_filters()}
    for nid in NODES:  # SDO responses too: canopen shares the transport's filtered bus
        assert {0x180 + nid, 0x280 + nid, 0x080 + nid, 0x580 + nid, 0x700 + nid} <= ids
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in vel.reply_filters())


# ------------------------------------------------------------------------------------------ params


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"node_ids": None}, r"driver\.params\.node_ids: expected a list of 6 node-IDs.*None"),
        ({"node_ids": [1, 2, 3]}, r"driver\.params\.node_ids: expected a list of 6.*\[1, 2, 3\]"),
        ({"node_ids": [1, 2, 3, 4, 5, 128]}, r"driver\.params\.node_ids: expected integers in 1\.\.127.*128"),
        ({"node_ids": [0, 2, 3, 4, 5, 6]}, r"driver\.params\.node_ids: expected integers in 1\.\.127"),
        ({"node_ids": [1, 2, 3, 3, 5, 5]}, r"driver\.params\.node_ids: duplicate node-ID\(s\) 3, 5"),
        ({"node_ids": [1, 2, 3, 4, 5, True]}, r"driver\.params\.node_ids: expected integers"),
        ({"counts_per_rad": -5.0}, r"driver\.params\.counts_per_rad: expected values > 0 \(got -5\.0\)"),
        ({"counts_per_rad": [1, 2]}, r"driver\.params\.counts_per_rad: expected one value or a list of 6"),
        ({"counts_per_rad": "1000"}, r"driver\.params\.counts_per_rad: expected a finite number \(got '1000'\)"),
        ({"rated_torque_mNm": 0}, r"driver\.params\.rated_torque_mNm: .*1\.\.4294967295 \(got 0\)"),
        ({"rated_torque_mNm": 12.5}, r"driver\.params\.rated_torque_mNm: expected .*integers"),
        ({"max_torque_permille": 40000}, r"driver\.params\.max_torque_permille: .*1\.\.32767 \(got 40000\)"),
        ({"max_torque_permille": [1000] * 5 + [0]}, r"driver\.params\.max_torque_permille: .*\[1000, "),
        ({"velocity_pdo": "yes"}, r"driver\.params\.velocity_pdo: expected true or false \(got 'yes'\)"),
        ({"velocity_pdo": True}, r"driver\.params\.counts_per_rad_per_s: required with velocity_pdo"),
        ({"counts_per_rad_per_s": 0}, r"driver\.params\.counts_per_rad_per_s: expected values > 0"),
        ({"direction": [1, -1, 1, 1, 1, 2]}, r"driver\.params\.direction: expected \+1 or -1.*2\]"),
        ({"offset": float("nan")}, r"driver\.params\.offset: expected a finite number \(got nan\)"),
        ({"step_timeout_s": 0}, r"driver\.params\.step_timeout_s: expected seconds in \(0, 60\] \(got 0\)"),
        ({"directoin": 1}, r"driver\.params\.directoin: unknown key; known keys: node_ids"),
        ({"counts_per_rad_per_s": None}, r"driver\.params\.counts_per_rad_per_s: expected a finite number \(got None"),
        ({"rated_torque_mNm": None}, r"driver\.params\.rated_torque_mNm: expected a finite number \(got None\)"),
        ({"heartbeat_node_id": 3}, r"driver\.params\.heartbeat_node_id: expected the host's own node-ID.* \(got 3\)"),
        ({"heartbeat_node_id": 128}, r"driver\.params\.heartbeat_node_id: expected the host's own node-ID"),
        ({"watchdog_s": 0}, r"driver\.params\.watchdog_s: expected seconds in \[0\.001, 60\] \(got 0\)"),
    ],
)
def test_parameter_errors_name_the_key_and_value(override, message):
    with pytest.raises(DriverError, match=message):
        cia402.DRIVER(params(**override), N)


def test_required_parameters():
    with pytest.raises(DriverError, match=r"driver\.params\.node_ids: required"):
        cia402.DRIVER({"counts_per_rad": 1.0}, N)
    with pytest.raises(DriverError, match=r"driver\.params\.counts_per_rad: required"):
        cia402.DRIVER({"node_ids": NODES}, N)
    with pytest.raises(DriverError, match=r"driver\.params: expected a mapping"):
        cia402.DRIVER([1, 2], N)


def test_per_joint_lists_and_defaults():
    c = cia402.parse_params(params(counts_per_rad=[1, 2, 3, 4, 5, 6], rated_torque_mNm=[1200] * 5 + [900.0]), N)
    assert c.counts_per_rad == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert c.rated_torque_mNm == (1200,) * 5 + (900,)
    assert c.max_torque_permille == (1000,) * N and c.direction == (1,) * N and c.offset == (0.0,) * N
    assert c.velocity_pdo is False and c.step_timeout_s == 0.5


def test_load_finds_driver_and_device():
    info = load("cia402")
    assert info.driver is cia402.Cia402Driver and issubclass(info.driver, Driver)
    assert info.device is cia402.Cia402Device and issubclass(info.device, Device)
    assert info.driver.name == info.device.name == "cia402"


# ------------------------------------------------------------------------- host + emulated drives


class FakeArm:
    """The EmulatedArm protocol with a memory. A fault is cleared by clear_fault unless sticky; a
    recurring one comes back when the drive enables the joint again."""

    def __init__(self, n: int = N):
        self.q = [0.1 * (j + 1) for j in range(n)]
        self.v = [0.01 * (j + 1) for j in range(n)]
        self.tau = [0.0] * n
        self.on = [False] * n
        self.faults: dict[int, str] = {}
        self.sticky: set[int] = set()
        self.recurring: dict[int, str] = {}
        self.cleared: list[int] = []
        self.commands: list[tuple[int, float]] = []  # non-zero set_torque calls

    def state(self, j):
        return self.q[j], self.v[j], self.tau[j]

    def set_torque(self, j, tau):
        if tau:
            self.commands.append((j, tau))
        if self.on[j]:
            if tau != self.tau[j]:
                self.q[j] += 0.25  # the command visibly moves the joint
            self.tau[j] = tau

    def set_enabled(self, j, enabled):
        self.on[j] = enabled
        if not enabled:
            self.tau[j] = 0.0
        elif j in self.recurring:
            self.faults[j] = self.recurring[j]

    def enabled(self, j):
        return self.on[j]

    def zero_position(self, j):
        self.q[j] = 0.0

    def fault(self, j):
        return self.faults.get(j)

    def clear_fault(self, j):
        self.cleared.append(j)
        if j not in self.sticky:
            self.faults.pop(j, None)

    # what hilctl.emulator's server and serving loop ask of their arm besides the protocol
    def joint_reply_faults(self):
        return False

    def silent(self, j):
        return False

    def clock(self):
        return time.monotonic()

    def start(self):
        pass

    def next_step_at(self):
        return self.clock() + 0.01

    def advance_to(self, now, max_steps=None):
        pass

    def reply_delay(self):
        return 0.0

    def garbled(self, j, msg):
        return msg


class FakeTransport:
    """Like hilctl.plants.can.CanTransport, minimal: one bus opened with the driver's reply filters, one
    Notifier feeding a queue (collect) and a canopen Network (configuration)."""

    def __init__(self, channel: str, driver: Driver):
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True,
                           can_filters=driver.reply_filters())
        self.rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.network = canopen.Network(self.bus)
        self.notifier = can.Notifier(self.bus, [self.rx.put, *self.network.listeners], timeout=0.05)
        self.network.notifier = self.notifier
        self.sent: list[can.Message] = []
        self.fail_sends = False

    def canopen_network(self) -> canopen.Network:
        return self.network

    def send(self, frames):
        if self.fail_sends:
            raise can.CanOperationError("bus off")
        for msg in frames:
            self.bus.send(msg)
            self.sent.append(msg)

    def send_periodic(self, msg, period_s):
        return self.bus.send_periodic(msg, period_s)

    def discard_stale(self) -> None:
        """Drop what is queued, as CanPlant.exchange does before each command: replies to a bring-up
        exchange that came after its deadline (50 ms; on a slow machine the drives' threads answer later)."""
        while True:
            try:
                self.rx.get_nowait()
            except queue.Empty:
                return

    def collect(self, driver, expected, timeout_s):
        deadline = time.monotonic() + timeout_s
        states: dict[int, JointState] = {}
        while len(states) < expected:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                msg = self.rx.get(timeout=remaining)
            except queue.Empty:
                break
            decoded = driver.decode(msg)
            if decoded is not None:
                states[decoded[0]] = decoded[1]
        return states

    def close(self):
        self.notifier.stop(timeout=1.0)
        self.bus.shutdown()


def sdo_barrier(network: canopen.Network, nid: int) -> None:
    """One SDO round trip: the device's reader thread has handled every frame sent before it, and every
    frame it sent before its answer is in the host's queue (one reader thread per bus, in order)."""
    node = canopen.RemoteNode(nid, build_object_dictionary(nid))
    node.associate_network(network)
    try:
        node.sdo.upload(0x1000, 0)
    finally:
        node.remove_network()


class Rig:
    def __init__(self, host_params: dict, device_params: dict | None = None, arm: FakeArm | None = None):
        self.channel = f"cia402-test-{os.getpid()}-{next(_channels)}"
        self.driver = cia402.DRIVER(host_params, N)
        self.arm = arm or FakeArm()
        self.device = cia402.DEVICE(device_params or host_params, N)
        self.dev_bus = can.Bus(interface="virtual", channel=self.channel, ignore_config=True)
        self.dev_net = canopen.Network(self.dev_bus)
        self.transport = None
        try:
            self.transport = FakeTransport(self.channel, self.driver)
            # canopen's connect() would start a Notifier with a 1 s cycle: stopping it takes that long
            self.dev_net.notifier = can.Notifier(self.dev_bus, self.dev_net.listeners, timeout=0.05)
            self.device.attach(self.dev_net, self.arm)
        except BaseException:
            self.close()
            raise

    def barrier(self):
        sdo_barrier(self.transport.network, self.device.config.node_ids[0])

    def states(self):
        return [self.device.state(j) for j in range(N)]

    def close(self):
        self.device.detach()
        if self.dev_net.notifier is not None:
            self.dev_net.notifier.stop(timeout=1.0)
        self.dev_bus.shutdown()
        if self.transport is not None:
            self.transport.close()


# The emulated drives answer from threads of this process: on a busy machine an SDO answer can take longer
# than canopen's 0.3 s, which these tests are not about (a real drive answers in milliseconds). The test of a
# silent drive sets canopen's own timeout back.
SDO_TIMEOUT_S = 5.0


@pytest.fixture
def rigs(monkeypatch):
    monkeypatch.setattr(canopen.sdo.client.SdoClient, "RESPONSE_TIMEOUT", SDO_TIMEOUT_S)
    made: list[Rig] = []

    def make(*args, **kw) -> Rig:
        rig = Rig(*args, **kw)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.close()


def test_bring_up_six_drives(rigs):
    host = params()
    del host["rated_torque_mNm"]  # read from the drives
    rig = rigs(host, params(rated_torque_mNm=[1200, 1300, 1400, 1500, 1600, 1700]))
    assert rig.states() == [SWITCH_ON_DISABLED] * N
    states = rig.driver.bring_up(rig.transport)

    assert rig.states() == [OPERATION_ENABLED] * N
    assert sorted(states) == list(range(N))
    for j, s in states.items():
        assert state_of(s.status) == OPERATION_ENABLED and s.fault is None
        assert s.q == pytest.approx(rig.arm.q[j], abs=1e-3) and s.tau == 0.0
    assert rig.driver.rated_torque_mNm() == [1200, 1300, 1400, 1500, 1600, 1700]

    for nid, node in rig.device.nodes.items():
        # RPDO1: valid on 0x200 + node, synchronous, controlword + target torque
        assert u32(node, 0x1400, 1) == 0x200 + nid
        assert u32(node, 0x1400, 2) == 1
        assert [u32(node, 0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60710010]
        # TPDO1: valid on 0x180 + node, synchronous, statusword + position + torque actual
        assert u32(node, 0x1800, 1) & ~(1 << 30) == 0x180 + nid
        assert u32(node, 0x1800, 2) == 1
        assert [u32(node, 0x1A00, s) for s in range(4)] == [3, 0x60410010, 0x60640020, 0x60770010]
        # every other PDO switched off (the factory TPDO3 was on)
        for index in (0x1401, 0x1402, 0x1403, 0x1801, 0x1802, 0x1803):
            assert node.sdo[index][1].raw & (1 << 31), hex(index)
        assert node.sdo[0x6060].raw == 10 and node.sdo[0x6061].raw == 10
        assert node.sdo[0x6071].raw == 0 and node.sdo[0x6072].raw == 1000
        assert node.nmt.state == "OPERATIONAL"
    assert rig.arm.commands == []  # zero torque throughout
    # the host's temporary RemoteNodes are gone from the shared network: no PDO decoding in its thread
    assert not any(0x180 <= cob < 0x580 for cob in rig.transport.network.subscribers)


def test_bring_up_again_without_shut_down(rigs):
    """As after a crashed session: the drives are found configured and enabled."""
    rig = rigs(params())
    rig.driver.bring_up(rig.transport)
    rig.transport.send(rig.driver.cycle(np.full(N, 0.3)).frames)
    rig.transport.collect(rig.driver, N, 0.5)
    states = rig.driver.bring_up(rig.transport)
    assert rig.states() == [OPERATION_ENABLED] * N and len(states) == N
    rig.barrier()
    assert rig.arm.tau == [0.0] * N  # the second bring-up zeroed the torque


def test_bring_up_with_velocity_pdo(rigs):
    rig = rigs(params(velocity_pdo=True, counts_per_rad_per_s=1000.0))
    states = rig.driver.bring_up(rig.transport)
    for nid, node in rig.device.nodes.items():
        assert u32(node, 0x1801, 1) & ~(1 << 30) == 0x280 + nid and u32(node, 0x1801, 2) == 1
        assert [u32(node, 0x1A01, s) for s in range(2)] == [1, 0x606C0020]
    for j, s in states.items():
        assert s.v == pytest.approx(rig.arm.v[j], abs=1e-3)


def test_bring_up_sets_the_interpolation_period_to_the_cycle(rigs):
    """0x60C2 = the control period (here 400 Hz: 25×10⁻⁴ s), written in pre-operational, read back."""
    rig = rigs(params())
    rig.driver.period_s = 1 / 400
    rig.driver.bring_up(rig.transport)
    for node in rig.device.nodes.values():
        assert node.sdo[0x60C2][1].raw == 25 and node.sdo[0x60C2][2].raw == -4


def test_a_drive_without_0x60c2_is_let_through_with_a_warning(rigs, caplog):
    rig = rigs(params())
    rig.driver.period_s = 1e-3
    missing = rig.device.nodes[NODES[2]]
    del missing.object_dictionary[0x60C2]
    rig.driver.bring_up(rig.transport)
    assert rig.states() == [OPERATION_ENABLED] * N
    assert f"CiA 402 node {NODES[2]}: no interpolation time period 0x60C2" in caplog.text
    assert [n.sdo[0x60C2][1].raw for nid, n in rig.device.nodes.items() if nid != NODES[2]] == [1] * (N - 1)


def test_a_drive_that_refuses_the_interpolation_period_refuses_bring_up(rigs):
    rig = rigs(params())
    rig.driver.period_s = 1 / 400
    rig.device.nodes[NODES[1]].object_dictionary[0x60C2][1].access_type = "ro"
    with pytest.raises(DriverError, match=rf"node {NODES[1]} \(joint 2\): interpolation time period 0x60C2: "
                                          r"writing 25×10\^-4 s refused: Code 0x06010002"):
        rig.driver.bring_up(rig.transport)
    assert OPERATION_ENABLED not in rig.states()
    refusing = rig.device.nodes[NODES[1]].sdo[0x60C2]
    assert (refusing[1].raw, refusing[2].raw) == (1, -3)  # its index put back: not left at 1×10⁻⁴ s


def test_a_drive_that_refuses_the_index_for_another_reason_is_reported_as_it_said(rigs):
    """Not read-only (0x06010002) but, say, not now (0x08000022): no guess at a fixed index."""
    from canopen.sdo import SdoAbortedError

    rig = rigs(params())
    rig.driver.period_s = 1 / 400
    node = rig.device.nodes[NODES[2]]
    original = node.set_data

    def set_data(index, subindex, data, check_writable=False):
        if (index, subindex) == (0x60C2, 2):
            raise SdoAbortedError(0x08000022)
        return original(index, subindex, data, check_writable)

    node.set_data = set_data
    with pytest.raises(DriverError, match=rf"node {NODES[2]} \(joint 3\): interpolation time period 0x60C2: "
                                          r"writing its index \(sub 2\) = -4 refused: Code 0x08000022"):
        rig.driver.bring_up(rig.transport)
    assert OPERATION_ENABLED not in rig.states()


def fixed_index(rig: Rig, node_id: int) -> None:
    """The drive's 0x60C2 index (sub 2) read-only at its default, −3 (milliseconds), as on many drives."""
    rig.device.nodes[node_id].object_dictionary[0x60C2][2].access_type = "ro"


def test_a_drive_with_a_fixed_index_gets_the_value_for_it(rigs):
    rig = rigs(params())
    rig.driver.period_s = 1 / 500  # 2 ms: 2 × 10⁻³ (the free choice as well)
    fixed_index(rig, NODES[0])
    rig.driver.bring_up(rig.transport)
    assert [(n.sdo[0x60C2][1].raw, n.sdo[0x60C2][2].raw) for n in rig.device.nodes.values()] == [(2, -3)] * N


@pytest.mark.parametrize("rate_hz, hint", [(400, "2.5 ms"), (300, "3.33333 ms")])
def test_a_drive_with_a_fixed_index_that_cannot_hold_the_period_refuses_bring_up(rigs, rate_hz, hint):
    """400 Hz on a drive fixed at 10⁻³ s: 2 or 3 ms, 20 % off; refused, with what to change."""
    rig = rigs(params())
    rig.driver.period_s = 1 / rate_hz
    fixed_index(rig, NODES[3])
    with pytest.raises(DriverError, match=rf"node {NODES[3]} \(joint 4\): interpolation time period 0x60C2: the "
                                          rf"drive keeps its index \(sub 2\) at -3 .*the {hint} cycle is no U8 × "
                                          r"10\^-3 s: choose a rate_hz"):
        rig.driver.bring_up(rig.transport)
    assert OPERATION_ENABLED not in rig.states()


def test_rated_torque_mismatch_is_refused(rigs):
    rig = rigs(params(), params(rated_torque_mNm=1500))
    # The configuration lock, before any controlword: it names each joint, the object and both values.
    with pytest.raises(MotorConfigMismatch, match=r"joint 1 \(node 3\): 0x6076 \(motor rated torque\) is 1500 "
                                                  r"mNm on the drive, the profile's driver\.params\.rated_torque_mNm "
                                                  r"is 1200"):
        rig.driver.bring_up(rig.transport)
    assert OPERATION_ENABLED not in rig.states()


def test_torque_reaches_the_arm_at_the_next_sync_and_replies_carry_the_state_before(rigs):
    rig = rigs(params())
    rig.driver.bring_up(rig.transport)
    rig.barrier()  # every reply the drives sent is in the queue: the late ones go, none to come
    rig.transport.discard_stale()
    q_before = list(rig.arm.q)
    tau = np.array([0.3, -0.3, 0.6, -0.6, 1.2, 0.0012])
    cycle = rig.driver.cycle(tau)
    rpdos, sync = cycle.frames[:-1], cycle.frames[-1]

    rig.transport.send(rpdos)
    rig.barrier()
    assert rig.arm.commands == [] and rig.arm.tau == [0.0] * N  # latched, not applied: no SYNC yet

    rig.transport.send([sync])
    replies = rig.transport.collect(rig.driver, cycle.expected, 0.5)
    rig.barrier()
    assert rig.arm.tau == pytest.approx(list(tau))
    assert sorted(replies) == list(range(N))
    for j, s in replies.items():  # sampled at the SYNC, before the command took effect
        assert s.tau == 0.0 and s.q == pytest.approx(q_before[j], abs=1e-3)

    nxt = rig.driver.cycle(tau)
    rig.transport.send(nxt.frames)
    replies = rig.transport.collect(rig.driver, nxt.expected, 0.5)
    for j, s in replies.items():
        assert s.tau == pytest.approx(tau[j], abs=1.2e-3)  # one ‰ of 1.2 N·m
        assert s.q == pytest.approx(q_before[j] + 0.25, abs=1e-3)
        assert s.fault is None


def test_emulated_drive_clamps_by_its_max_torque(rigs):
    rig = rigs(params(max_torque_permille=32767), params(max_torque_permille=32767))
    rig.driver.bring_up(rig.transport)
    node = rig.device.nodes[NODES[0]]
    node.data_store[0x6072][0] = struct.pack("<H", 100)  # the drive's own limit, lower than the host's
    cycle = rig.driver.cycle(np.full(N, 0.6))
    rig.transport.send(cycle.frames)
    rig.transport.collect(rig.driver, N, 0.5)
    rig.barrier()
    assert rig.arm.tau[0] == pytest.approx(0.12)  # 100 ‰ of 1.2 N·m
    assert rig.arm.tau[1] == pytest.approx(0.6)  # 500 ‰


def test_drive_in_fault_at_start_is_reset_once_and_comes_up(rigs):
    arm = FakeArm()
    arm.faults[2] = "overcurrent"
    rig = rigs(params(), arm=arm)
    assert rig.device.state(2) == FAULT and rig.device.statusword(2) == 0x0218
    states = rig.driver.bring_up(rig.transport)
    assert rig.states() == [OPERATION_ENABLED] * N
    assert arm.cleared == [2]  # exactly one fault reset
    assert states[2].fault is None
    resets = [m for m in rig.transport.sent if m.arbitration_id == 0x200 + NODES[2] and m.data[0] == 0x80]
    assert resets  # the rising edge went out over the RPDO


def test_drive_that_stays_in_fault_refuses_bring_up(rigs):
    arm = FakeArm()
    arm.faults[4] = "overcurrent"
    arm.sticky.add(4)
    rig = rigs(params(step_timeout_s=0.2), arm=arm)
    with pytest.raises(DriverError) as err:
        rig.driver.bring_up(rig.transport)
    text = str(err.value)
    assert "node 7 (joint 5) stays in FAULT after a fault reset" in text
    assert "0x2310" in text and "statusword 0x0218" in text
    assert arm.cleared == [4]  # one reset, not a loop of them
    rig.barrier()
    assert OPERATION_ENABLED not in rig.states()
    assert all(s in (READY, SWITCH_ON_DISABLED, FAULT) for s in rig.states())
    assert arm.on == [False] * N and arm.commands == []
    assert all(node.nmt.state == "PRE-OPERATIONAL" for node in rig.device.nodes.values())


def test_drive_that_faults_again_after_its_reset_refuses_bring_up(rigs):
    arm = FakeArm()
    arm.faults[1] = "overcurrent"
    arm.recurring[1] = "overcurrent"  # comes back as soon as the drive enables the joint
    rig = rigs(params(step_timeout_s=0.2), arm=arm)
    with pytest.raises(DriverError, match=r"node 4 \(joint 2\) faulted again after its fault reset"):
        rig.driver.bring_up(rig.transport)
    assert arm.cleared == [1]
    rig.barrier()
    assert OPERATION_ENABLED not in rig.states()


def test_silent_drive_refuses_bring_up(rigs, monkeypatch):
    monkeypatch.setattr(canopen.sdo.client.SdoClient, "RESPONSE_TIMEOUT", 0.3)  # canopen's own: nobody answers
    dev = params(node_ids=NODES[:5] + [42])
    rig = rigs(params(step_timeout_s=0.2), dev)
    with pytest.raises(DriverError, match=r"node 8 \(joint 6\): no SDO answer"):
        rig.driver.bring_up(rig.transport)


def test_running_statusword_other_than_enabled_is_a_fault(rigs):
    rig = rigs(params())
    rig.driver.bring_up(rig.transport)
    _, state = rig.driver.decode(frame(0x180 + NODES[3], "17 02 00 00 00 00 00 00"))  # quick stop active
    assert "node 6 left OPERATION ENABLED: QUICK STOP ACTIVE" in state.fault


def test_fault_while_running_sends_one_emcy(rigs):
    rig = rigs(params())
    rig.driver.bring_up(rig.transport)
    rig.arm.faults[0] = "overcurrent"
    seen = []
    for _ in range(3):
        rig.transport.send(rig.driver.cycle(np.zeros(N)).frames)
        rig.barrier()
        while True:
            try:
                msg = rig.transport.rx.get_nowait()
            except queue.Empty:
                break
            decoded = rig.driver.decode(msg)
            if decoded and decoded[0] == 0:
                seen.append((msg.arbitration_id, decoded[1]))
    emcys = [s for cob, s in seen if cob == 0x080 + NODES[0]]
    assert len(emcys) == 1 and "0x2310" in emcys[0].fault
    assert rig.device.state(0) == FAULT and rig.arm.on[0] is False
    assert any(cob == 0x180 + NODES[0] and "FAULT" in (s.fault or "") for cob, s in seen)


def test_shut_down_disables_every_drive(rigs):
    rig = rigs(params())
    rig.driver.bring_up(rig.transport)
    rig.transport.send(rig.driver.cycle(np.full(N, 0.5)).frames)
    rig.transport.collect(rig.driver, N, 0.5)
    rig.driver.shut_down(rig.transport)
    rig.barrier()
    assert all(s in (READY, SWITCH_ON_DISABLED) for s in rig.states())
    assert rig.arm.on == [False] * N and rig.arm.tau == [0.0] * N
    assert all(node.nmt.state == "PRE-OPERATIONAL" for node in rig.device.nodes.values())
    controlwords = [m.data[0] for m in rig.transport.sent if m.arbitration_id == 0x200 + NODES[0]]
    tail = [cw for i, cw in enumerate(controlwords) if i == 0 or cw != controlwords[i - 1]]
    assert tail[-3:] == [0x0F, 0x07, 0x06]


def test_shut_down_never_raises(rigs, caplog):
    """Best effort on every stop: shut_down returns whatever fails, says in the log what failed (so the
    failure did happen), and leaves the driver out of its running state."""
    rig = rigs(params())
    assert rig.driver.shut_down(rig.transport) is None  # before any bring-up
    rig.barrier()
    assert OPERATION_ENABLED not in rig.states() and rig.arm.on == [False] * N  # it enabled nothing
    rig.driver.bring_up(rig.transport)
    rig.transport.fail_sends = True
    caplog.clear()
    assert rig.driver.shut_down(rig.transport) is None  # the bus is gone
    assert "CiA 402 shut-down: exchange with controlwords" in caplog.text
    quick_stop = frame(0x180 + NODES[3], "17 02 00 00 00 00 00 00")
    assert rig.driver.decode(quick_stop)[1].fault is None  # no longer running: not a running drive's fault
    caplog.clear()
    assert rig.driver.shut_down(object()) is None  # not even a transport
    assert "CiA 402 shut-down" in caplog.text


def test_probe_reads_without_enabling(rigs):
    arm = FakeArm()
    arm.faults[3] = "overcurrent"
    arm.sticky.add(3)
    rig = rigs(params(), params(node_ids=NODES[:5] + [42]), arm=arm)  # node 8 does not answer
    states = rig.driver.probe(rig.transport)
    assert sorted(states) == [0, 1, 2, 3, 4]
    for j in (0, 1, 2, 4):
        assert states[j].q == pytest.approx(arm.q[j], abs=1e-3) and states[j].fault is None
        assert state_of(states[j].status) == SWITCH_ON_DISABLED
    assert "node 6 in FAULT" in states[3].fault and "0x2310" in states[3].fault
    assert rig.states()[:5] == [SWITCH_ON_DISABLED] * 3 + [FAULT, SWITCH_ON_DISABLED]
    assert arm.on == [False] * N


def test_device_refuses_remapping_a_valid_pdo(rigs):
    rig = rigs(params())
    nid = NODES[0]
    node = canopen.RemoteNode(nid, build_object_dictionary(nid))
    node.associate_network(rig.transport.network)
    try:
        with pytest.raises(canopen.SdoAbortedError):  # RPDO1 is valid: its mapping is locked
            node.sdo.download(0x1600, 0, b"\x00")
        with pytest.raises(canopen.SdoAbortedError):  # CST is the only mode
            node.sdo.download(0x6060, 0, struct.pack("<b", 8))
        node.sdo.download(0x1400, 1, struct.pack("<L", 0x80000200 + nid))
        node.sdo.download(0x1600, 0, b"\x00")
        node.sdo.download(0x1600, 1, struct.pack("<L", 0x60640020))  # position actual is not writable
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo.download(0x1600, 0, b"\x01")
    finally:
        node.remove_network()


def test_with_the_real_transport_and_emulator(rigs):
    """The same driver through hilctl's CanTransport and EmulatorServer (skipped where they are absent)."""
    plants_can = pytest.importorskip("hilctl.plants.can")
    emulator = pytest.importorskip("hilctl.emulator")
    channel = f"cia402-test-{os.getpid()}-{next(_channels)}"
    p = params()
    host, arm, device = cia402.DRIVER(p, N), FakeArm(), cia402.DEVICE(p, N)
    server_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    server = transport = None
    try:
        server = emulator.ServedThread(emulator.EmulatorServer(device, arm, cia402.DRIVER(p, N), server_bus.send,
                                                               server_bus), server_bus)
        transport = plants_can.CanTransport(plants_can.open_bus("virtual", channel, 1_000_000, host.reply_filters()))
        states = host.bring_up(transport)
        assert [device.state(j) for j in range(N)] == [OPERATION_ENABLED] * N and len(states) == N
        transport.discard_stale(host)
        for _ in range(3):
            cycle = host.cycle(np.full(N, 0.3))
            transport.send(cycle.frames)
            replies = transport.collect(host, cycle.expected, 0.5)
            assert len(replies) == N and all(s.fault is None for s in replies.values())
        assert arm.tau == pytest.approx([0.3] * N)
        host.shut_down(transport)
        sdo_barrier(transport.canopen_network(), NODES[0])
        assert all(device.state(j) in (READY, SWITCH_ON_DISABLED) for j in range(N))
        assert server.server.errors == 0
    finally:
        device.detach()
        if transport is not None:
            transport.close()
        if server is not None:
            server.close()
        server_bus.shutdown()
