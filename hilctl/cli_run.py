"""`hilctl run`, `emulate` and `profiles`: a run with its preflight, consent, live view and summary."""

from __future__ import annotations

import signal
from pathlib import Path

import typer
from rich.table import Table

from hilctl.cli_app import (
    InterruptNoted,
    RunProgress,
    StrategyName,
    app,
    checkpoint,
    compiled_on_two_cores,
    console,
    err_console,
    interrupt_state,
    interruptible,
    name_of,
    show_comparison,
    stop_on,
)
from hilctl.errors import HilctlError
from hilctl.text import plain, shown


@app.command()
@interruptible
def run(
    profile: str = typer.Option("sim", "--profile", "-p", help="Profile name (see `hilctl profiles`) or a YAML path."),
    set_: list[str] | None = typer.Option(
        None, "--set", metavar="KEY=VALUE",
        help="Override any profile key, dotted, e.g. --set observer.kalman.omega0=30 (repeatable)."),
    duration: float | None = typer.Option(None, "--duration", help="Run length in seconds (profile: duration_s)."),
    controller: StrategyName | None = typer.Option(
        None, "--controller", "-c", help="Run only this strategy (profile: controllers)."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the measurement noise (profile: seed)."),
    emulate: bool = typer.Option(
        False, "--emulate", help="CAN profiles: run the whole CAN path against an emulated arm in a process of "
                                 "its own instead of the hardware (over vcan0 where it is up, else socketcand on "
                                 "127.0.0.1; with --interface virtual, in this process)."),
    interface: str | None = typer.Option(None, "--interface", help="CAN profiles: python-can interface "
                                                                  "(profile: bus.interface), e.g. socketcan."),
    channel: str | None = typer.Option(None, "--channel", help="CAN profiles: channel (profile: bus.channel), "
                                                               "e.g. can0 or vcan0."),
    yes: bool = typer.Option(False, "--yes", "-y", help="CAN profiles: consent to enabling torque without "
                                                       "the interactive prompt (the preflight still runs)."),
    live: str | None = typer.Option(
        None, "--live", metavar="[HOST:]PORT",
        help="Serve the run live to Foxglove over its WebSocket protocol, the log's topics and schemas "
             "(--live alone: 127.0.0.1:8765; a host beyond loopback only when given). In simulation the run "
             "is paced to real time."),
    live_rate: float | None = typer.Option(
        None, "--live-rate", metavar="HZ", help="With --live: cycles a second sent to viewers, every Nth cycle "
                                                "as logged (default 100; at or above the loop's rate, every cycle)."),
    live_wait: bool = typer.Option(False, "--live-wait", help="With --live: start the run only once a viewer "
                                                              "subscribes to /hil/cycle."),
    no_pace: bool = typer.Option(False, "--no-pace", help="With --live in simulation: run as fast as the machine "
                                                          "can instead of in real time."),
) -> None:
    """Run the profile's experiment: one run and one MCAP log (logs/) per strategy, then a summary.

    On a CAN profile hilctl first checks the bus load, then shows a preflight table (which bus, each
    joint's answer, position and faults) and, on any bus but an emulated arm's, asks before enabling
    torque."""
    from hilctl.experiment import Experiment, writable_log_dir
    from hilctl.profile import load_profile

    controller = name_of(controller)
    options = {
        "duration_s": (f"--duration {duration}", duration),
        "controllers": (f"--controller {controller}", None if controller is None else [controller]),
        "seed": (f"--seed {seed}", seed),
    }
    lp = load_profile(profile, set_ or [], options)
    if lp.profile.plant.kind != "can" and (emulate or interface or channel):
        raise HilctlError(f"{lp.source}: --emulate, --interface and --channel need a CAN profile "
                          "(plant.kind: can), e.g. --profile canbus")
    address = _live_address(live, live_rate, live_wait, no_pace)
    paced = address is not None and not no_pace
    experiments: list = []
    try:
        with compiled_on_two_cores(lp, leave_stretches=True) as compiled_cycles:
            for name in lp.profile.controllers:  # an emulated arm starts beside the first one's kernels only
                experiments.append(Experiment(lp, name, emulate, interface, channel, paced,
                                              early_emulator=not experiments, compiled_cycles=compiled_cycles))
        checkpoint()  # a Ctrl-C while the kernels loaded may have been swallowed: the run must not start
        writable_log_dir(lp)  # after every other check, so bad input leaves no folder; before the bus opens
        stop_on(signal.SIGTERM, signal.SIGHUP)
        server = None if address is None else _serve_live(address, experiments, live_rate, live_wait)
    except BaseException:
        for exp in experiments:
            exp.close()
        raise
    try:
        results, faulted = _run_all(lp, experiments, yes)
    finally:
        if server is not None:
            server.close()
    if len(results) > 1:
        _compare_after_run(results)
    if faulted:
        raise typer.Exit(1)


def _run_all(lp, experiments, yes: bool) -> tuple[list, bool]:
    faulted, results = False, []
    for exp in experiments:
        checkpoint()
        if exp.plant_kind.on_bus:
            preflight(exp, yes)
        with RunProgress(f"{lp.source.stem} · {exp.controller}", exp.n_cycles, exp.dt) as progress:
            result = exp.run(progress.update)
            progress.update(result.outcome.cycles)
        _print_summary(result)
        if result.outcome.interrupted:
            interrupt_state["seen"], interrupt_state["said"] = None, True  # handled: the run stopped and said so
            raise typer.Exit(130)
        faulted |= result.outcome.fault
        results.append(result)
    return results, faulted


def _live_address(live: str | None, live_rate: float | None, live_wait: bool, no_pace: bool):
    from hilctl.live import decimation, parse_address

    if live is None:
        given = [name for name, value in (("--live-rate", live_rate is not None), ("--live-wait", live_wait),
                                          ("--no-pace", no_pace)) if value]
        if given:
            raise HilctlError(f"{', '.join(given)} need{'s' if len(given) == 1 else ''} --live")
        return None
    if live_rate is not None:
        decimation(1.0, live_rate)  # a rate that is no rate fails now, before the set-up
    return parse_address(live)


def announce_live(server, what: str) -> None:
    """Where to connect, and a warning when that is beyond this machine."""
    from hilctl.live import is_loopback

    console.print(f"live view: [bold]{server.url}[/bold] ({what}) — in Foxglove: Open connection → Foxglove "
                  "WebSocket → this URL", highlight=False, soft_wrap=True)
    if not is_loopback(server.host):
        console.print(f"[yellow]note: the live view is served on {shown(server.host)}, beyond this machine: anyone "
                      "who can reach that address sees it (no authentication)[/yellow]", highlight=False,
                      soft_wrap=True)


def _serve_live(address, experiments, live_rate: float | None, live_wait: bool):
    """The live view's server, started before the first run (a viewer can connect during the set-up)."""
    from hilctl.live import DEFAULT_RATE_HZ, LiveServer, decimation

    first = experiments[0]
    every = decimation(first.lp.profile.rate_hz, DEFAULT_RATE_HZ if live_rate is None else live_rate)
    server = LiveServer(*address, first.log_fields, first.robot.n, first.extra_topics, every)
    for exp in experiments:
        exp.live = server
    rate = first.lp.profile.rate_hz / every
    announce_live(server, f"{rate:g} cycles/s, 1 in {every}")
    if live_wait:
        console.print("waiting for a viewer to subscribe to /hil/cycle (Ctrl-C to give up)", highlight=False)
        try:
            server.wait_for_viewer()
        except BaseException:
            server.close()
            raise
    return server


def _compare_after_run(results) -> None:
    """A profile with several strategies ends with their comparison, figures beside the logs."""
    from hilctl.log_reader import read_log
    from hilctl.report import analyse

    datas = [read_log(r.log_path) for r in results]
    first = results[0].log_path
    folder = first.parent / f"{first.stem.rsplit('-' + results[0].controller, 1)[0]}-compare"
    console.rule("comparison")
    show_comparison(datas, [analyse(d) for d in datas], None, None, folder)


def preflight(exp, yes: bool) -> None:
    """Before torque: the bus, each joint's answer, position and faults; consent off the virtual bus."""
    from hilctl.render import preflight_table

    try:
        session = exp.connect()
        rows = session.preflight()
    except BaseException:
        exp.close()
        raise
    console.print(preflight_table(rows, session, exp.bus_load, exp.lp.profile))
    bad = [r.joint for r in rows if not (r.answered and r.within_limits and r.fault is None)]
    if bad:
        exp.close()
        raise HilctlError(f"preflight failed for {', '.join(bad)}: not enabling torque")
    if session.needs_consent and not yes and not typer.confirm(
            "Enable torque and run the trajectory on this arm?", default=False):
        exp.close()
        raise HilctlError("no consent: torque not enabled (pass --yes to skip the prompt)")
    exp.consented = True


def _print_summary(result) -> None:
    from hilctl.render import summary_table, timing_table

    console.print(summary_table(result))
    if result.outcome.timing is not None:
        console.print(timing_table(result))
    for note in result.notes:
        console.print(f"[yellow]note: {shown(note)}[/yellow]", highlight=False, soft_wrap=True)
    console.print(f"log: [bold]{shown(result.log_path)}[/bold] ({result.outcome.cycles} cycles)", soft_wrap=True)
    if result.outcome.fault:
        err_console.print(f"[red]run stopped: {shown(result.outcome.reason)}[/red]", highlight=False, soft_wrap=True)


@app.command()
@interruptible
def emulate(
    profile: str = typer.Option("canbus", "--profile", "-p", help="A CAN profile: its driver, IDs and arm."),
    set_: list[str] | None = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override any profile key."),
    interface: str = typer.Option(
        "socketcand", "--interface",
        help="python-can interface: socketcand (a server on 127.0.0.1, no kernel CAN needed; classic frames "
             "only), hilctl-unix (a Unix socket at the --channel path; CAN FD too) or e.g. socketcan."),
    channel: str | None = typer.Option(
        None, "--channel", help="Channel: socketcand's channel name (default: the profile's bus.channel), or a "
                                "virtual bus such as vcan0 (never the arm's own)."),
    port: int = typer.Option(29536, "--port", help="socketcand: the TCP port on 127.0.0.1 (0: any free one)."),
) -> None:
    """Serve an emulated arm: the device side of the profile's driver, backed by the simulated arm,
    answering like the hardware (until Ctrl-C), for a `hilctl run` in a second terminal. By default a
    socketcand server on 127.0.0.1:29536 (then `hilctl run -p PROFILE --interface socketcand`); with
    `--interface socketcan --channel vcan0`, on a virtual SocketCAN bus. Never on the real arm's bus: an
    emulated arm there would answer in its place."""
    from hilctl.canrun import ServedArm
    from hilctl.emulator import serve, settle_heap
    from hilctl.profile import load_profile

    lp = load_profile(profile, set_ or [])
    stop_on(signal.SIGTERM, signal.SIGHUP)
    served = ServedArm(lp, interface, channel or lp.profile.bus.channel, port=port)
    try:
        settle_heap()  # before the arm says it is there: the collection takes a while, a frame must not wait
        console.print(plain(f"emulating the {lp.profile.driver.name} arm of profile {lp.source.stem} on "
                            f"{served.describe()} — Ctrl-C to stop"), markup=False, highlight=False)
        if interface == "socketcand":
            where = "" if served.port == lp.profile.bus.port else f" --set bus.port={served.port}"
            console.print(plain(f"connect with: hilctl run -p {profile} --interface socketcand{where}"),
                          markup=False, highlight=False)
        elif interface == "hilctl-unix":
            console.print(plain(f"connect with: hilctl run -p {profile} --interface hilctl-unix --channel "
                                f"{served.channel}"), markup=False, highlight=False)
        # What the motors do of themselves (watchdog set, enabled, disabled by their own watchdog), as it happens.
        served.arm.listeners.append(lambda text: console.print(plain(text), markup=False, highlight=False))
        served.arm.start()
        serve(served.server, served.bus, InterruptNoted())
        checkpoint()  # a Ctrl-C that landed in a finalizer (settle_heap's collection) stopped serve: it ends here
    except KeyboardInterrupt:
        interrupt_state["seen"] = None  # the way this command ends
        console.print(f"stopped; handled {served.server.handled} frames, {served.server.errors} errors",
                      highlight=False)
    finally:
        served.close()


@app.command()
@interruptible
def profiles() -> None:
    """List the profiles hilctl can find (./profiles first, then the ones it ships), one line each."""
    from hilctl.errors import ProfileError
    from hilctl.profile import read_yaml_mapping, shipped_profiles

    found = dict(shipped_profiles())
    local = Path("profiles")
    if local.is_dir():
        found.update({p.stem: p for p in sorted(local.glob("*.yaml"))})
    table = Table(box=None, show_header=False)
    for name in sorted(found):
        try:  # read as a profile is (a FIFO there must not hang the listing)
            description = read_yaml_mapping(found[name]).get("description", "")
        except ProfileError as exc:
            description = f"(unreadable: {str(exc).removeprefix(str(found[name]) + ': ')})"
        text = plain(description if isinstance(description, str) else repr(description))
        table.add_row(f"[bold]{shown(name)}[/bold]", shown(text[:200] + ("…" if len(text) > 200 else "")))
    console.print(table)
