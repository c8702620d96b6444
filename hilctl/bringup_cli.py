"""`hilctl motors`, `monitor` and `zero`: a new arm's bring-up commands, before any torque (the work is in
hilctl.bringup). Registered on hilctl.cli_app's app."""

from __future__ import annotations

import typer

from hilctl.cli_app import app, console, interrupt_state, interruptible, write_json
from hilctl.cli_run import announce_live
from hilctl.errors import HilctlError
from hilctl.text import plain


@app.command()
@interruptible
def motors(
    profile: str = typer.Option("canbus", "--profile", "-p", help="A CAN profile: its driver, IDs and ranges."),
    set_: list[str] | None = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override any profile key."),
    emulate: bool = typer.Option(False, "--emulate", help="Ask the profile's emulated arm instead of the hardware."),
    interface: str | None = typer.Option(None, "--interface", help="python-can interface (profile: bus.interface)."),
    channel: str | None = typer.Option(None, "--channel", help="Channel (profile: bus.channel)."),
    json_out: str | None = typer.Option(None, "--json", metavar="FILE", help="Also write the result as JSON "
                                                                           "(- for standard output)."),
    persist: bool = typer.Option(False, "--persist", help="Damiao: store the configuration (with the watchdog "
                                                          "hilctl sets) in the motors' flash. Flash has limited "
                                                          "write cycles: only once it is right."),
) -> None:
    """Each motor's own configuration (mode, ranges, IDs, bit rate, watchdog, identity) and its differences
    from the profile, before any torque: nothing is enabled. Exit 1 when a motor differs from the profile."""
    from hilctl.bringup import motors_table, read_motors
    from hilctl.profile import load_profile

    lp = load_profile(profile, set_ or [])
    report = read_motors(lp, emulate, interface, channel, persist)
    if json_out is not None:
        write_json(json_out, report.as_json())
    if json_out != "-":
        console.print(motors_table(report))
    if report.mismatched:
        raise typer.Exit(1)


@app.command()
@interruptible
def zero(
    profile: str = typer.Option("canbus", "--profile", "-p", help="A CAN profile."),
    joint: str = typer.Option(..., "--joint", help="Joint number (1-based), a list such as 1,3, or all."),
    set_: list[str] | None = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override any profile key."),
    emulate: bool = typer.Option(False, "--emulate", help="The profile's emulated arm instead of the hardware."),
    interface: str | None = typer.Option(None, "--interface", help="python-can interface (profile: bus.interface)."),
    channel: str | None = typer.Option(None, "--channel", help="Channel (profile: bus.channel)."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Do not ask for confirmation."),
) -> None:
    """Make the current pose zero for the given joints, refused while any has torque on. MIT motors: the
    set-zero frame (stored in the motor's flash); CiA 402: prints the driver.params.offset that reads the
    pose as zero (hilctl writes no drive's home offset)."""
    from hilctl.bringup import open_session, parse_joints, zero_joints
    from hilctl.profile import load_profile

    lp = load_profile(profile, set_ or [])
    session = open_session(lp, emulate, interface, channel, "zero")
    try:
        joints = parse_joints(joint, session.robot.joint_names)
        names = ", ".join(f"{j + 1} {session.robot.joint_names[j]}" for j in joints)
        if not yes and not typer.confirm(f"Make the current pose zero for joint(s) {names}?", default=False):
            raise HilctlError("not confirmed: nothing was zeroed")
        done = zero_joints(session, joints)
    finally:
        session.close()
    if done["offset"] is None:
        console.print(plain(f"zeroed joint(s) {done['joints']} (set-zero frame sent)"), markup=False, highlight=False)
    else:
        values = ", ".join(f"{x:.6g}" for x in done["offset"])
        console.print(plain(f"put in the profile: driver.params.offset: [{values}]"), markup=False, highlight=False)


@app.command()
@interruptible
def monitor(
    profile: str = typer.Option("canbus", "--profile", "-p", help="A CAN profile."),
    set_: list[str] | None = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override any profile key."),
    emulate: bool = typer.Option(False, "--emulate", help="The profile's emulated arm instead of the hardware."),
    interface: str | None = typer.Option(None, "--interface", help="python-can interface (profile: bus.interface)."),
    channel: str | None = typer.Option(None, "--channel", help="Channel (profile: bus.channel)."),
    duration: float | None = typer.Option(None, "--duration", min=0.0, help="Stop after this many seconds "
                                                                            "(default: at Ctrl-C)."),
    log: bool = typer.Option(False, "--log", help="Also write every reading to an MCAP log in the profile's "
                                                  "log.dir (topic /monitor/joints); its path is the last line."),
    live: str | None = typer.Option(
        None, "--live", metavar="[HOST:]PORT",
        help="Serve every reading live to Foxglove over its WebSocket protocol, topic /monitor/joints (--live "
             "alone: 127.0.0.1:8765; a host beyond loopback only when given)."),
) -> None:
    """Torque off: each joint's position, velocity, torque, temperatures and status, about 20 times a
    second, positions near a limit highlighted, until Ctrl-C or --duration: turn the joints by hand to
    check signs and limits."""
    import time

    from rich.live import Live

    from hilctl.bringup import MonitorOutputs, monitor_table, open_session
    from hilctl.profile import load_profile

    lp = load_profile(profile, set_ or [])
    address = None
    if live is not None:
        from hilctl.live import parse_address

        address = parse_address(live)
    if log:
        from hilctl.experiment import writable_log_dir

        writable_log_dir(lp)  # before the bus is opened
    session = open_session(lp, emulate, interface, channel, "monitor")
    margin = 2 * lp.profile.safety.position_margin
    outputs, reason = None, "completed"
    try:
        outputs = MonitorOutputs(lp, session, log, address)
        if outputs.server is not None:
            announce_live(outputs.server, "readings")
        t0 = time.monotonic()
        end = None if duration is None else t0 + duration
        with Live(console=console, auto_refresh=False) as shown_live:
            while end is None or time.monotonic() < end:
                started = time.monotonic()
                states = session.host.probe(session.transport)
                session.transport.discard_stale(session.host)
                outputs.reading(started - t0, states)
                shown_live.update(monitor_table(session, states, margin), refresh=True)
                time.sleep(max(0.0, 0.05 - (time.monotonic() - started)))
    except KeyboardInterrupt:
        interrupt_state["seen"] = None  # the way this command ends
        reason = "interrupted (Ctrl-C)"
    finally:
        session.close()
        if outputs is not None:
            outputs.close(reason)
    if outputs is not None and outputs.log is not None:
        if not console.is_terminal:
            console.line()  # rich's Live leaves its last render without a line end when not on a terminal
        console.print(plain(f"log: {outputs.log.path}"), markup=False, highlight=False, soft_wrap=True)
