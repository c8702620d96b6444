"""Everything a run on a CAN bus needs besides the loop: the driver from the profile, the bus-load
check, the bus (or an emulated arm on a virtual bus), the preflight, and tidy closing."""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass

import numpy as np

from hilctl import driver as drivers
from hilctl.emulator import EmulatedArm, EmulatorServer, InjectedFaults
from hilctl.errors import HilctlError, ProfileError
from hilctl.model import Robot
from hilctl.plants.can import CanPlant, CanTransport, check_bus_load, open_bus
from hilctl.profile import LoadedProfile

_virtual_channels = itertools.count(1)


def make_driver(lp: LoadedProfile, n: int) -> drivers.Driver:
    try:
        info = drivers.load(lp.profile.driver.name)
    except drivers.DriverError as exc:
        raise ProfileError(f"{lp.where('driver.name')}: {exc}") from None
    try:
        return info.driver(dict(lp.profile.driver.params), n)
    except drivers.DriverError as exc:  # the joint count is the robot's: say so, it may be the mismatch
        raise ProfileError(f"{lp.source}: {exc}; robot.urdf {lp.profile.robot.urdf!r} has {n} joints") from None


def reply_timeout(lp: LoadedProfile, host: drivers.Driver) -> float:
    """How long a cycle waits for replies: at least the frames' time on the wire, less than a period."""
    p = lp.profile
    wire = host.bits_per_cycle() / p.bus.bitrate
    period = 1.0 / p.rate_hz
    timeout = p.bus.reply_timeout_s if p.bus.reply_timeout_s is not None else min(wire + 0.25 * period, 0.9 * period)
    if not wire <= timeout < period:
        raise ProfileError(f"{lp.where('bus.reply_timeout_s')} = {timeout * 1e3:.3g} ms: must be at least the "
                           f"{wire * 1e3:.3g} ms the cycle's frames take on the wire and less than the "
                           f"{period * 1e3:.3g} ms period")
    return timeout


def bus_load(lp: LoadedProfile, host: drivers.Driver) -> float:
    p = lp.profile
    try:
        load = check_bus_load(host.bits_per_cycle(), p.bus.bitrate, p.rate_hz, p.bus.max_load, lp.where("rate_hz"))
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
    return InjectedFaults(
        silent={j - 1: t for j, t in f.silent.items()},
        malformed={j - 1: t for j, t in f.malformed.items()},
        wrong_id={j - 1: t for j, t in f.wrong_id.items()},
        motor_fault={j - 1: (t, name) for j, (t, name) in f.motor_fault.items()},
        late_from_s=f.late_from_s, late_s=f.late_s, die_at_s=f.die_at_s,
    )


class EmulatedCanPlant(CanPlant):
    """The CAN plant of an in-process emulated arm: same code path, plus the arm's ground truth."""

    has_truth = True

    def __init__(self, driver, transport, reply_timeout_s, arm: EmulatedArm):
        super().__init__(driver, transport, reply_timeout_s)
        self.arm = arm

    def truth(self):
        return self.arm.truth()


class ServedArm:
    """An emulated arm answering on a bus: the profile's device side over the simulated arm."""

    def __init__(self, lp: LoadedProfile, robot: Robot, interface: str, channel: str, sim_plant_factory):
        p = lp.profile
        info = drivers.load(p.driver.name)
        if info.device is None:
            raise HilctlError(f"driver {info.name!r} has no emulated device")
        self.interface, self.channel = interface, channel
        try:
            device = info.device(dict(p.driver.params), robot.n)
            host_view = info.driver(dict(p.driver.params), robot.n)  # tells the joints of replies apart
        except drivers.DriverError as exc:
            raise ProfileError(f"{lp.source}: {exc}") from None
        self.arm = EmulatedArm(sim_plant_factory(1.0 / p.emulator.physics_rate_hz), p.emulator.watchdog_s,
                               injected_faults(lp, robot.n))
        self.bus = open_bus(interface, channel, p.bus.bitrate, device.request_filters())
        try:
            self.server = EmulatorServer(self.bus, device, self.arm, host_view)
        except BaseException:
            self.bus.shutdown()
            raise
        self.arm.start()

    @property
    def handled(self) -> int:
        return self.server.handled

    @property
    def errors(self) -> int:
        return self.server.errors

    def close(self) -> None:
        self.server.close()
        self.bus.shutdown()
        self.arm.stop()

    def __enter__(self) -> ServedArm:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(lp: LoadedProfile, interface: str | None, channel: str | None) -> ServedArm:
    """`hilctl emulate`: the profile's arm, emulated, on the profile's (or the given) bus."""
    from hilctl.builders import load_robot, make_plant

    robot = load_robot(lp)
    return ServedArm(lp, robot, interface or lp.profile.bus.interface, channel or lp.profile.bus.channel,
                     lambda dt: make_plant(lp, robot, dt))


@dataclass
class PreflightRow:
    joint: str
    answered: bool
    q: float
    within_limits: bool
    fault: str | None


class CanSession:
    """The bus (and, with emulate, the emulated arm) of one CAN run. Close it in every case."""

    def __init__(self, lp: LoadedProfile, robot: Robot, host: drivers.Driver, emulate: bool,
                 interface: str | None, channel: str | None, sim_plant_factory):
        p = lp.profile
        self.lp, self.robot, self.host = lp, robot, host
        self.emulated = emulate
        self.interface = "virtual" if emulate and interface is None else (interface or p.bus.interface)
        self.channel = (f"hilctl-emulated-{os.getpid()}-{next(_virtual_channels)}"
                        if emulate and channel is None else (channel or p.bus.channel))
        self.server = self.arm = None
        self.transport: CanTransport | None = None
        try:
            if emulate:
                self._start_emulator(sim_plant_factory)
            bus = open_bus(self.interface, self.channel, p.bus.bitrate, host.reply_filters())
            self.transport = CanTransport(bus)
        except BaseException:
            self.close()
            raise
        timeout = reply_timeout(lp, host)
        plant_cls = EmulatedCanPlant if emulate else CanPlant
        extra = (self.arm,) if emulate else ()
        self.plant = plant_cls(host, self.transport, timeout, *extra)

    def _start_emulator(self, sim_plant_factory) -> None:
        self.server = ServedArm(self.lp, self.robot, self.interface, self.channel, sim_plant_factory)
        self.arm = self.server.arm

    def realtime_threads(self) -> tuple[int, ...]:
        """The threads the loop waits on, for the loop's real-time priority: the bus reader, and the one
        an in-process emulated arm answers on (real motors are never starved by the host's load). Not the
        arm's physics: it does not block when it falls behind, and under SCHED_FIFO that would starve the
        machine."""
        threads = self.transport.reader_threads()
        if self.server is not None:
            threads += self.server.server.threads()
        return threads

    @property
    def needs_consent(self) -> bool:
        """Torque on anything but python-can's in-process virtual bus is a real arm, or may be."""
        return self.interface != "virtual"

    def preflight(self) -> list[PreflightRow]:
        states = self.host.probe(self.transport)
        self.transport.discard_stale(self.host)
        lim = self.robot.limits
        rows = []
        for j, name in enumerate(self.robot.joint_names):
            st = states.get(j)
            q = np.nan if st is None else st.q
            rows.append(PreflightRow(name, st is not None, q, bool(lim.q_min[j] <= q <= lim.q_max[j]),
                                     None if st is None else st.fault))
        return rows

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
        if self.server is not None:
            self.server.close()


def can_interfaces_available() -> bool:
    """Whether this kernel can open AF_CAN sockets (vcan tests skip where it cannot)."""
    import socket

    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return True
    except (AttributeError, OSError):
        return False

