"""Everything a run on a CAN bus needs besides the loop: the driver from the profile, the bus-load
check, the bus (or an emulated arm: in its own process, in this one, or in lockstep), the preflight, and
tidy closing."""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from hilctl import driver as drivers
from hilctl.builders import load_robot, make_plant
from hilctl.emulator import MAX_CATCH_UP_STEPS, EmulatedArm, EmulatorServer, InjectedFaults, ServedThread
from hilctl.emulator_process import EmulatorProcess
from hilctl.errors import HilctlError, ProfileError
from hilctl.lockstep import LockstepBus, SteppedTime
from hilctl.model import Robot
from hilctl.plants.can import (
    CANFD_MTU,
    UNIX_INTERFACE,
    BusError,
    CanPlant,
    CanTransport,
    check_bus_load,
    fd_frame_time_s,
    interface_mtu,
    open_bus,
)
from hilctl.profile import LoadedProfile
from hilctl.socketcand import DEFAULT_PORT, SocketcandServerBus
from hilctl.text import plain
from hilctl.unixcan import UnixCanServerBus

_virtual_channels = itertools.count(1)


def driver_info(lp: LoadedProfile) -> drivers.DriverInfo:
    try:
        return drivers.load(lp.profile.driver.name)
    except drivers.DriverError as exc:
        raise ProfileError(f"{lp.where('driver.name')}: {exc}") from None


def param_error(lp: LoadedProfile, exc: drivers.DriverError) -> ProfileError:
    """A driver's error names its driver.params key: blame the --set that gave it, else the profile file."""
    text = str(exc)
    for key, label in lp.overridden.items():
        if key.startswith("driver.params") and text.startswith(key):
            return ProfileError(f"{label}: {text}")
    return ProfileError(f"{lp.source}: {text}")


def make_driver(lp: LoadedProfile, n: int) -> drivers.Driver:
    info = driver_info(lp)
    try:
        host = info.driver(dict(lp.profile.driver.params), n)
        bus = lp.profile.bus
        host.bus_bitrate, host.bus_fd = motor_bitrate(bus, bus.fd), bus.fd
        host.period_s = 1.0 / lp.profile.rate_hz
        return host
    except drivers.DriverError as exc:  # the joint count is the robot's: say so, it may be the mismatch
        raise ProfileError(f"{param_error(lp, exc)}; robot.urdf {lp.profile.robot.urdf!r} has {n} joints") from None


def periodic_bits_per_cycle(lp: LoadedProfile, host: drivers.Driver) -> float:
    """A cycle's share of the classic frames the interface sends beside the cycles (a CiA 402 host's
    heartbeat), with worst-case bit stuffing."""
    period = 1.0 / lp.profile.rate_hz
    return sum(drivers.frame_bits(n) * period / every for n, every in host.periodic_frames())


def bits_per_cycle(lp: LoadedProfile, host: drivers.Driver) -> float:
    """A classic bus's bits per cycle: the cycle's frames and its share of the periodic ones."""
    return host.bits_per_cycle() + periodic_bits_per_cycle(lp, host)


def wire_time(lp: LoadedProfile, host: drivers.Driver) -> float:
    """Seconds one cycle's frames take on the bus, with worst-case bit stuffing; the periodic frames beside
    the cycle (classic frames, at the nominal rate) count by their share of a period."""
    bus = lp.profile.bus
    periodic = periodic_bits_per_cycle(lp, host) / bus.bitrate
    if not bus.fd:
        return host.bits_per_cycle() / bus.bitrate + periodic
    sizes = host.frame_sizes()
    if sizes is None:
        raise ProfileError(f"{lp.where('bus.fd')}: driver {lp.profile.driver.name!r} does not state the sizes of "
                           "its frames, so its CAN FD bus load is unknown; use a classic bus (bus.fd: false)")
    if bus.bitrate_switch and bus.data_bitrate is None:
        raise ProfileError(f"{lp.where('bus.data_bitrate')}: missing; CAN FD with bit-rate switching "
                           "(bus.bitrate_switch: true) needs the data phase's bit rate, e.g. 5000000")
    if bus.bitrate_switch and bus.data_bitrate < bus.bitrate:
        raise ProfileError(f"{lp.where('bus.data_bitrate')} = {bus.data_bitrate}: below the nominal bus.bitrate "
                           f"{bus.bitrate}; the data phase is the faster one")
    data_rate = bus.data_bitrate or bus.bitrate
    try:
        return sum(fd_frame_time_s(n, bus.bitrate, data_rate, bus.bitrate_switch) for n in sizes) + periodic
    except ValueError as exc:
        raise ProfileError(f"driver {lp.profile.driver.name!r}: {exc}") from None


def describe_bus(bus) -> str:
    """The bus's bit rates in words, e.g. for a refusal."""
    if not bus.fd:
        return f"a {bus.bitrate / 1e6:g} Mbit/s bus"
    if not bus.bitrate_switch:
        return f"a CAN FD bus at {bus.bitrate / 1e6:g} Mbit/s without bit-rate switching"
    return f"a CAN FD bus at {bus.bitrate / 1e6:g} Mbit/s nominal, {bus.data_bitrate / 1e6:g} Mbit/s data"


def reply_timeout(lp: LoadedProfile, host: drivers.Driver) -> float:
    """How long a cycle waits for replies: at least the frames' time on the wire, less than a period."""
    p = lp.profile
    wire = wire_time(lp, host)
    period = 1.0 / p.rate_hz
    timeout = p.bus.reply_timeout_s if p.bus.reply_timeout_s is not None else min(wire + 0.25 * period, 0.9 * period)
    if not wire <= timeout < period:
        raise ProfileError(f"{lp.where('bus.reply_timeout_s')} = {timeout * 1e3:.3g} ms: must be at least the "
                           f"{wire * 1e3:.3g} ms the cycle's frames take on the wire and less than the "
                           f"{period * 1e3:.3g} ms period")
    return timeout


def bus_load(lp: LoadedProfile, host: drivers.Driver) -> float:
    p = lp.profile
    cycle_s = wire_time(lp, host)
    if p.bus.fd:
        cost = f"{cycle_s * 1e6:.1f} µs of frames a cycle"
        remedy = "raise bus.data_bitrate, or split the joints over two buses"
    else:
        cost = f"{bits_per_cycle(lp, host):.0f} bits a cycle"
        remedy = "raise the bitrate, or split the joints over two buses / use CAN FD (bus.fd)"
    try:
        load = check_bus_load(cycle_s, p.rate_hz, p.bus.max_load, lp.where("rate_hz"), describe_bus(p.bus), cost,
                              remedy)
    except HilctlError as exc:
        raise ProfileError(str(exc)) from None
    reply_timeout(lp, host)
    return load


def injected_faults(lp: LoadedProfile, n: int) -> InjectedFaults:
    f = lp.profile.emulator.faults
    for key in ("silent", "malformed", "wrong_id", "motor_fault"):
        bad = [j for j in getattr(f, key) if not 1 <= j <= n]
        if bad:  # a fault that silently never happens would make a rehearsal pass that should fail
            raise ProfileError(f"{lp.where(f'emulator.faults.{key}')}: joint {bad[0]} does not exist "
                               f"(joints are numbered 1 to {n})")
    known = driver_info(lp).injectable_faults
    for joint, (_, name) in f.motor_fault.items():
        if known is not None and "".join(ch for ch in name.lower() if ch.isalnum()) not in known:
            raise ProfileError(f"{plain(lp.where('emulator.faults.motor_fault'))}: joint {joint}: unknown fault "
                               f"{plain(repr(name))} for driver {lp.profile.driver.name}; known: "
                               f"{', '.join(sorted(known))}")
    return InjectedFaults(
        silent={j - 1: t for j, t in f.silent.items()},
        malformed={j - 1: t for j, t in f.malformed.items()},
        wrong_id={j - 1: t for j, t in f.wrong_id.items()},
        motor_fault={j - 1: (t, name) for j, (t, name) in f.motor_fault.items()},
        late_from_s=f.late_from_s, late_s=f.late_s, die_at_s=f.die_at_s,
    )


class EmulatedCanPlant(CanPlant):
    """The CAN plant of an emulated arm: the same code path, plus the arm's ground truth."""

    has_truth = True

    def __init__(self, driver, transport, reply_timeout_s, truth: Callable[[], tuple], max_send_gap_s=math.inf):
        super().__init__(driver, transport, reply_timeout_s, max_send_gap_s)
        self.truth = truth


class ServedArm:
    """An emulated arm answering on a bus: the profile's device side over the simulated arm. With a
    `clock` and no interface it has no bus of its own (lockstep: hilctl.lockstep connects it)."""

    def __init__(self, lp: LoadedProfile, interface: str | None, channel: str, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, clock: Callable[[], float] = time.monotonic):
        p = lp.profile
        self.robot = robot = load_robot(lp)
        info = driver_info(lp)
        if info.device is None:
            raise HilctlError(f"driver {info.name!r} has no emulated device")
        self.interface, self.channel = interface or "lockstep", channel
        self.host = self.port = None
        self.fd = emulator_fd(lp)
        try:
            device = info.device(dict(p.driver.params), robot.n)
            host_view = info.driver(dict(p.driver.params), robot.n)  # tells the joints of replies apart
        except drivers.DriverError as exc:
            raise param_error(lp, exc) from None
        try:
            device.set_factory(dict(p.emulator.motor_config), motor_bitrate(p.bus, self.fd))
        except drivers.DriverError as exc:
            raise ProfileError(f"{lp.where('emulator.motor_config')}: {exc}") from None
        physics = make_plant(lp, robot, 1.0 / p.emulator.physics_rate_hz)
        # No watchdog until the host sets the motors' own, as real motors ship.
        self.arm = EmulatedArm(physics, None, injected_faults(lp, robot.n), clock,
                               None if interface is None else MAX_CATCH_UP_STEPS)
        self.bus = None
        if interface == "socketcand" and self.fd:
            raise BusError(f"cannot serve CAN FD over socketcand (python-can's client carries classic frames "
                           f"only): use --interface socketcan on an FD-capable vcan0 (MTU 72), or "
                           f"{UNIX_INTERFACE} with a socket path as the channel")
        if interface == "socketcand":
            try:
                self.bus = SocketcandServerBus(channel, host, port)  # no filters: the device ignores others
            except can.CanError as exc:
                raise BusError(f"cannot serve socketcand: {exc}") from None
            self.host, self.port = self.bus.host, self.bus.port
        elif interface == UNIX_INTERFACE:
            try:
                self.bus = UnixCanServerBus(channel)
            except can.CanError as exc:
                raise BusError(f"cannot serve {UNIX_INTERFACE}: {exc}") from None
        elif interface is not None:
            self.bus = open_bus(interface, channel, p.bus.bitrate, device.request_filters(), fd=self.fd)
        try:
            self.server = EmulatorServer(device, self.arm, host_view, self.bus.send if self.bus else None, self.bus,
                                         fd=self.fd, brs=p.bus.bitrate_switch)
        except BaseException:
            self.close()
            raise

    def describe(self) -> str:
        where = f" at {self.host}:{self.port}" if self.port is not None else ""
        return f"{self.interface}:{self.channel}{where}"

    def close(self) -> None:
        if getattr(self, "server", None) is not None:
            self.server.close()
        if self.bus is not None:
            self.bus.shutdown()


EMULATE_MODES = ("process", "thread", "lockstep")


def motor_bitrate(bus, fd: bool) -> int:
    """The bit rate a Damiao-style motor's bit-rate register names on this bus: on CAN FD the data phase's,
    else the bus's."""
    return (bus.data_bitrate or bus.bitrate) if fd else bus.bitrate


def emulator_fd(lp: LoadedProfile) -> bool:
    """Whether the emulated motors answer in CAN FD frames: emulator.fd, else as the bus."""
    fd = lp.profile.emulator.fd
    return lp.profile.bus.fd if fd is None else fd


def emulator_bus(lp: LoadedProfile) -> tuple[str, str]:
    """Where `--emulate` puts the arm: SocketCAN vcan0 where one is up (FD-capable, MTU 72, where FD
    frames are spoken), else socketcand on 127.0.0.1 for classic frames and hilctl's Unix-socket
    interface for FD ones (python-can's socketcand client has no FD). The Unix socket's path is the
    emulator process's to choose (channel "")."""
    fd = lp.profile.bus.fd or emulator_fd(lp)
    if vcan0_up() and (not fd or (interface_mtu("vcan0") or 0) >= CANFD_MTU):
        return "socketcan", "vcan0"
    if fd:
        return UNIX_INTERFACE, ""
    return "socketcand", lp.profile.bus.channel


def start_emulator(lp: LoadedProfile, interface: str | None, channel: str | None, n: int) -> EmulatorProcess:
    """The emulated arm's process for `--emulate`, started, not yet waited for: on `interface` and
    `channel` (default the profile's channel), or without an interface on the bus emulator_bus picks
    (its channel as it gives it: "" leaves a Unix socket's path to EmulatorProcess, in a private folder)."""
    if interface is None:
        interface, channel = emulator_bus(lp)
    elif not channel:
        channel = lp.profile.bus.channel
    return EmulatorProcess(lp, interface, channel, n)


@dataclass
class PreflightRow:
    joint: str
    answered: bool
    q: float
    within_limits: bool
    fault: str | None
    config: dict | None = None  # the motor's own configuration as the driver read it back


class CanSession:
    """The bus (and, when emulated, the emulated arm) of one CAN run. Close it in every case.

    emulate: None (the profile's bus), "process" (the arm in a child process: what --emulate means),
    "thread" (in this process, on python-can's virtual bus) or "lockstep" (inside the exchange, on the
    stepped `time`; hilctl.lockstep)."""

    def __init__(self, lp: LoadedProfile, robot: Robot, host: drivers.Driver, emulate: str | None,
                 interface: str | None, channel: str | None, time: SteppedTime | None = None,
                 process: EmulatorProcess | None = None):
        """process: for emulate "process", the emulated arm's process if it was started already."""
        p = lp.profile
        self.lp, self.robot, self.host = lp, robot, host
        self.emulated = emulate
        self.process: EmulatorProcess | None = None
        self.served: ServedArm | None = None
        self.thread: ServedThread | None = None
        self.transport: CanTransport | None = None
        self.interface, self.channel = interface or p.bus.interface, channel or p.bus.channel
        timeout = reply_timeout(lp, host)
        truth = None
        fd = {"fd": p.bus.fd, "data_bitrate": p.bus.data_bitrate}
        try:
            if emulate == "process":
                self.process = process or start_emulator(lp, interface, channel, robot.n)
                self.process.wait_ready()
                options = {"host": self.process.host, "port": self.process.port} if self.process.port else {}
                self.interface, self.channel = self.process.interface, self.process.channel
                bus = open_bus(self.interface, self.channel, p.bus.bitrate, host.reply_filters(), **fd, **options)
                truth = self.process.truth.read
            elif emulate == "thread":
                self.interface = "virtual"
                self.channel = f"hilctl-emulated-{os.getpid()}-{next(_virtual_channels)}"
                self.served = ServedArm(lp, self.interface, self.channel)
                self.thread = ServedThread(self.served.server, self.served.bus)
                bus = open_bus(self.interface, self.channel, p.bus.bitrate, host.reply_filters(), **fd)
                truth = self.served.arm.truth
            elif emulate == "lockstep":
                self.interface = self.channel = "lockstep"
                self.served = ServedArm(lp, None, self.channel, clock=time)
                bus = LockstepBus(time, can_filters=host.reply_filters())
                bus.connect(self.served.server)
                self.served.arm.start()
                truth = self.served.arm.truth
            else:
                options = {"host": p.bus.host, "port": p.bus.port} if self.interface == "socketcand" else {}
                bus = open_bus(self.interface, self.channel, p.bus.bitrate, host.reply_filters(), **fd, **options)
            self.transport = CanTransport(bus, fd=p.bus.fd, brs=p.bus.bitrate_switch)
        except BaseException:
            self.close()
            raise
        # Between two cycles' commands the loop's own stall check allows max_missed_periods and a period:
        # one more period, so that the plant's check fires only on a stall that came after the loop's.
        max_send_gap = (p.safety.max_missed_periods + 2) / p.rate_hz
        self.plant = (CanPlant(host, self.transport, timeout, max_send_gap) if truth is None
                      else EmulatedCanPlant(host, self.transport, timeout, truth, max_send_gap))

    @property
    def arm(self) -> EmulatedArm | None:
        """The emulated arm, where it lives in this process (in lockstep or on a thread)."""
        return None if self.served is None else self.served.arm

    def describe(self) -> str:
        """The bus, for the run's header: which interface, and what is on its far end."""
        if self.process is not None:
            return self.process.describe()
        if self.emulated:
            return f"{self.interface}:{self.channel} (emulated arm, in this process)"
        return f"{self.interface}:{self.channel}"

    def realtime_threads(self) -> tuple[int, ...]:
        """The threads the loop waits on, for the loop's real-time priority: the bus reader, and an
        in-process emulated arm's (real motors are never starved by the host's load)."""
        threads = self.transport.reader_threads()
        if self.thread is not None:
            threads += self.thread.threads()
        return threads

    @property
    def needs_consent(self) -> bool:
        """Torque on anything but an emulated arm or python-can's in-process virtual bus is a real arm,
        or may be."""
        return not self.emulated and self.interface != "virtual"

    def motor_config(self) -> list[dict]:
        """Each motor's own configuration, read once per session before any enable frame: the driver sets
        the motors' watchdogs and refuses a motor whose configuration is not the profile's."""
        if self.host.motors is None:
            self.host.configure(self.transport)
            self.transport.discard_stale(self.host)
        return self.host.motors

    def preflight(self) -> list[PreflightRow]:
        """Each joint's answer, position, faults and configuration. A motor whose configuration is not the
        profile's refuses the run here (MotorConfigMismatch); one that does not answer the configuration
        reads shows in the table, and the run is refused as for any joint that does not answer."""
        unread = None
        try:
            motors = self.motor_config()
        except drivers.MotorConfigMismatch:
            raise
        except drivers.DriverError as exc:
            unread, motors = exc, []
        states = self.host.probe(self.transport)
        self.transport.discard_stale(self.host)
        self.transport.check_format()  # before anything is enabled
        lim = self.robot.limits
        rows = []
        for j, name in enumerate(self.robot.joint_names):
            st = states.get(j)
            q = np.nan if st is None else st.q
            rows.append(PreflightRow(name, st is not None, q, bool(lim.q_min[j] <= q <= lim.q_max[j]),
                                     None if st is None else st.fault, motors[j] if j < len(motors) else None))
        if unread is not None and all(r.answered and r.within_limits and r.fault is None for r in rows):
            raise unread  # every joint answers, yet the configuration could not be read: no torque either
        for r in rows:
            if unread is not None and not r.answered:
                r.fault = str(unread)  # what the configuration read found: where to look
        return rows

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
        if self.thread is not None:
            self.thread.close()
        if self.served is not None:
            self.served.close()
        if self.process is not None:
            self.process.close()


def can_interfaces_available() -> bool:
    """Whether this kernel can open AF_CAN sockets (vcan tests skip where it cannot)."""
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False


def vcan0_up() -> bool:
    flags = Path("/sys/class/net/vcan0/flags")
    try:
        return can_interfaces_available() and bool(int(flags.read_text(), 16) & 0x1)  # IFF_UP
    except (OSError, ValueError):
        return False

