"""Bring-up of a new arm, before any torque: what each motor says of itself (`hilctl motors`)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from rich.table import Table

from hilctl.builders import load_robot
from hilctl.canrun import CanSession, make_driver
from hilctl.errors import HilctlError
from hilctl.log_format import EVENT_TOPIC, log_time
from hilctl.profile import LoadedProfile
from hilctl.text import shown


@dataclass
class MotorsReport:
    bus: str
    joints: list[dict]  # {"index", "name", "config", "mismatches"}

    def as_json(self) -> dict:
        return {"bus": self.bus, "joints": self.joints}

    @property
    def mismatched(self) -> bool:
        return any(j["mismatches"] for j in self.joints)


def open_session(lp: LoadedProfile, emulate: bool, interface: str | None, channel: str | None,
                 command: str) -> CanSession:
    """The profile's bus (or its emulated arm: in its own process; on the virtual interface, in this one)."""
    if lp.profile.plant.kind != "can":
        raise HilctlError(f"{lp.source}: `hilctl {command}` needs a CAN profile (plant.kind: can), e.g. --profile "
                          f"canbus")
    robot = load_robot(lp)
    host = make_driver(lp, robot.n)
    mode = ("thread" if interface == "virtual" else "process") if emulate else None
    return CanSession(lp, robot, host, mode, interface, channel)


def read_motors(lp: LoadedProfile, emulate: bool, interface: str | None, channel: str | None,
                persist: bool = False) -> MotorsReport:
    """Open the profile's bus (or start its emulated arm), set the motors' watchdogs as a run would, read
    each motor's configuration and compare it with the profile; nothing is enabled. persist: then store
    it in the motors' flash (Damiao), which has limited write cycles."""
    session = open_session(lp, emulate, interface, channel, "motors")
    host = session.host
    robot = session.robot
    try:
        configs = host.configure(session.transport, strict=False)
        session.transport.discard_stale(host)
        mismatches = getattr(host, "mismatches", None) or [[] for _ in range(robot.n)]
        if persist:
            if any(mismatches):
                raise HilctlError("not storing a configuration that differs from the profile: fix it first")
            host.persist(session.transport)
        joints = [{"index": j + 1, "name": name, "config": configs[j] if j < len(configs) else {},
                   "mismatches": mismatches[j]} for j, name in enumerate(robot.joint_names)]
        return MotorsReport(session.describe(), joints)
    finally:
        session.close()


def motors_table(report: MotorsReport) -> Table:
    table = Table(title=shown(f"motors on {report.bus}"), title_justify="left")
    for column in ("joint", "configuration", "differences from the profile"):
        table.add_column(column, overflow="fold")
    for j in report.joints:
        config = ", ".join(f"{k} {_value(k, v)}" for k, v in j["config"].items())
        table.add_row(shown(f"{j['index']} {j['name']}"), shown(config),
                      shown("; ".join(j["mismatches"])) if j["mismatches"] else "none")
    return table


def _value(key: str, v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if key.endswith("_id") and isinstance(v, int) and not isinstance(v, bool):
        return f"0x{v:03X}"
    return str(v)


# --- hilctl zero -------------------------------------------------------------------------------------------

def parse_joints(text: str, names: tuple[str, ...]) -> list[int]:
    """`--joint N` (1-based) or `all`, as 0-based indices."""
    if text.strip().lower() == "all":
        return list(range(len(names)))
    try:
        picked = sorted({int(part) for part in text.split(",")})
    except ValueError:
        raise HilctlError(f"--joint {text!r}: expected a joint number (1 to {len(names)}), a list such as 1,3, "
                          f"or all") from None
    bad = [j for j in picked if not 1 <= j <= len(names)]
    if bad:
        raise HilctlError(f"--joint {text!r}: joint {bad[0]} does not exist (joints are numbered 1 to {len(names)})")
    return [j - 1 for j in picked]


def torque_on(host, states: dict) -> list[int]:
    """Joints whose motor reports torque enabled (Damiao status 1; CiA 402 OPERATION ENABLED)."""
    on = []
    for j, s in states.items():
        if host.name == "mit" and host.config.variant == "damiao" and s.status == 0x1:
            on.append(j)
        elif host.name == "cia402" and s.status & 0x6F == 0x27:
            on.append(j)
    return on


def zero_joints(session: CanSession, joints: list[int]) -> dict:
    """Make the current pose zero for these joints, refused while any of them has torque on. MIT motors:
    the set-zero frame (FF…FE, stored in the motor's flash); CiA 402: the profile's offset that makes the
    pose read zero, to put in driver.params.offset (hilctl writes no drive's home offset). Returns
    {"joints": [...], "offset": [...] or None}."""
    host = session.host
    states = host.probe(session.transport)
    session.transport.discard_stale(host)
    silent = [j + 1 for j in joints if j not in states]
    if silent:
        raise HilctlError(f"joint(s) {silent} do not answer: nothing was zeroed")
    on = [j + 1 for j in torque_on(host, states) if j in joints]
    if on:
        raise HilctlError(f"joint(s) {on} have torque on: disable them first (nothing was zeroed)")
    if host.name == "mit":
        frames = host.set_zero_frames()
        session.transport.send([frames[j] for j in joints])
        return {"joints": [j + 1 for j in joints], "offset": None}
    offset = list(host.config.offset)
    for j in joints:
        offset[j] = offset[j] - states[j].q  # q reads direction·counts/cpr + offset: this offset reads 0 now
    return {"joints": [j + 1 for j in joints], "offset": offset}


# --- hilctl monitor ----------------------------------------------------------------------------------------

def monitor_sample(t: float, states: dict, n: int) -> dict:
    """One /monitor/joints message: each joint's state, null where the joint did not answer."""
    got = [states.get(j) for j in range(n)]

    def each(name: str) -> list:
        return [None if s is None else getattr(s, name) for s in got]

    return {"t": t, "q": each("q"), "v": each("v"), "tau": each("tau"),
            "temperatures": [[] if s is None else list(s.temperatures) for s in got], "status": each("status"),
            "fault": each("fault")}


class MonitorOutputs:
    """Where `hilctl monitor` sends each reading besides its table: an MCAP log (--log) and a live view
    (--live), both on /monitor/joints, with a start and a stop event."""

    def __init__(self, lp: LoadedProfile, session: CanSession, log: bool, live: tuple[str, int] | None):
        from hilctl.log_format import MONITOR_TOPIC

        self.n, self.topic = session.robot.n, MONITOR_TOPIC
        self.log = _monitor_log(lp, session) if log else None
        self.server = None
        if live is not None:
            from hilctl.live import LiveServer

            self.server = LiveServer(*live, None, self.n, (MONITOR_TOPIC,))
        self.start_ns = self.log.start_ns if self.log is not None else time.time_ns()
        self.t = 0.0
        self._event("start", "monitor started", f"{session.describe()}, torque off")

    def reading(self, t: float, states: dict) -> None:
        self.t = t
        sample = monitor_sample(t, states, self.n)
        if self.log is not None:
            self.log.record(self.topic, t, sample)
        if self.server is not None:
            self.server.publish(self.topic, log_time(self.start_ns, t), sample)

    def close(self, reason: str) -> None:
        self._event("stop", reason)
        if self.log is not None:
            self.log.close()
        if self.server is not None:
            self.server.close()

    def _event(self, kind: str, reason: str, detail: str = "") -> None:
        if self.log is not None:
            self.log.event(self.t, kind, reason, detail)
        if self.server is not None:
            self.server.publish(EVENT_TOPIC, log_time(self.start_ns, self.t),
                                {"t": self.t, "kind": kind, "reason": reason, "detail": detail})


def _monitor_log(lp: LoadedProfile, session: CanSession):
    """A RunLog with no cycles, named like a run's with `monitor` for the controller; its metadata the
    profile's and the bus's."""
    from datetime import datetime

    import yaml

    from hilctl import __version__
    from hilctl.experiment import log_path_for, writable_log_dir
    from hilctl.log import RunLog
    from hilctl.log_format import MONITOR_TOPIC

    robot = session.robot
    metadata = {"profile_name": lp.source.stem, "profile_source": str(lp.source),
                "profile": yaml.safe_dump(lp.profile.model_dump(mode="json"), sort_keys=False), "controller": "monitor",
                "plant": lp.profile.plant.kind, "joint_names": ",".join(robot.joint_names), "bus": session.describe(),
                "hilctl_version": __version__}
    path = log_path_for(writable_log_dir(lp), lp.source.stem, "monitor", datetime.now())
    return RunLog(path, robot.n, False, metadata, extra_topics=(MONITOR_TOPIC,))


def monitor_table(session: CanSession, states: dict, margin: float) -> Table:
    """Each joint's state with torque off; a position within `margin` of a limit is highlighted."""
    lim = session.robot.limits
    table = Table(title=shown(f"monitor · {session.describe()} · torque off · Ctrl-C to stop"), title_justify="left")
    for column in ("joint", "q (rad)", "v (rad/s)", "τ (N·m)", "temperatures (°C)", "status"):
        table.add_column(column)
    for j, name in enumerate(session.robot.joint_names):
        s = states.get(j)
        if s is None:
            table.add_row(shown(f"{j + 1} {name}"), "[red]no answer[/red]", "—", "—", "—", "—")
            continue
        near = not (lim.q_min[j] + margin < s.q < lim.q_max[j] - margin)
        q = f"{s.q:+.4f}" + (f"  [limits {lim.q_min[j]:+.2f} … {lim.q_max[j]:+.2f}]" if near else "")
        table.add_row(shown(f"{j + 1} {name}"), f"[bold yellow]{q}[/bold yellow]" if near else q, f"{s.v:+.3f}",
                      f"{s.tau:+.3f}", ", ".join(f"{t:.0f}" for t in s.temperatures) or "—",
                      shown(s.fault or f"0x{s.status:X}"))
    return table
