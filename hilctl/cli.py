"""The `hilctl` command line. Thin: parse, load the profile, call one library function, render.

Heavy modules (numpy, Pinocchio, mcap) are imported inside the commands so `hilctl --help` is quick.
"""

from __future__ import annotations

import os
import signal
import sys
import threading


def _interrupted_while_starting(signum, frame) -> None:
    """Ctrl-C before main() runs (the imports take a few tenths of a second): nothing is open yet."""
    os.write(2, b"hilctl: interrupted\n")
    os._exit(130)


if os.path.basename(sys.argv[0]) in ("hilctl", "__main__.py"):  # the program, not a library import
    signal.signal(signal.SIGINT, _interrupted_while_starting)

import functools  # noqa: E402
import logging  # noqa: E402
from pathlib import Path  # noqa: E402

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from hilctl.errors import HilctlError  # noqa: E402
from hilctl.text import plain, shown  # noqa: E402

app = typer.Typer(
    help="Trajectory-tracking experiments (EKF-ESO + NFTSMC) on a six-axis arm, simulated or over CAN.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# No emoji codes: text such as "loguniform:-1:1" must print as typed, not as a thumbs-down.
console = Console(emoji=False)
err_console = Console(stderr=True, emoji=False)
INTERNAL_ERRORS_RAISE = "HILCTL_RAISE_INTERNAL_ERRORS"  # set by the test suite: an internal error fails it
_signals = {"seen": None, "said": False}  # the last interrupting signal (even one a library swallowed); told?


def interruptible(command):
    """A Ctrl-C anywhere in a command is one line and exit 130. Click would print an empty line and
    "Aborted!" with exit 1; and a KeyboardInterrupt raised inside a finaliser (while the compiled kernels
    load) is swallowed by Python, so the signal is also noted and acted on at the command's checkpoints."""
    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            result = command(*args, **kwargs)
            checkpoint()
            return result
        except KeyboardInterrupt:
            _say_interrupted()
            raise typer.Exit(130) from None
    return wrapper


def checkpoint() -> None:
    """Raise the interrupt that a library swallowed: nothing goes on after Ctrl-C."""
    if _signals["seen"] is not None:
        raise KeyboardInterrupt(_signals["seen"])


def _say_interrupted() -> None:
    if not _signals["said"]:
        _signals["said"] = True
        err_console.print("hilctl: interrupted", markup=False, highlight=False)


@app.command()
@interruptible
def run(
    profile: str = typer.Option("sim", "--profile", "-p", help="Profile name (see `hilctl profiles`) or a YAML path."),
    set_: list[str] | None = typer.Option(
        None, "--set", metavar="KEY=VALUE",
        help="Override any profile key, dotted, e.g. --set observer.kalman.omega0=30 (repeatable)."),
    duration: float | None = typer.Option(None, "--duration", help="Run length in seconds (profile: duration_s)."),
    controller: str | None = typer.Option(
        None, "--controller", "-c",
        help="Run only this strategy: nftsmc, e-nftsmc, e-e-nftsmc or ctc-pd (profile: controllers)."),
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
) -> None:
    """Run the profile's experiment: one run and one MCAP log (logs/) per strategy, then a summary.

    On a CAN profile hilctl first checks the bus load, then shows a preflight table (which bus, each
    joint's answer, position and faults) and, on any bus but an emulated arm's, asks before enabling
    torque."""
    from hilctl.experiment import Experiment, writable_log_dir
    from hilctl.profile import load_profile

    options = {
        "duration_s": (f"--duration {duration}", duration),
        "controllers": (f"--controller {controller}", None if controller is None else [controller]),
        "seed": (f"--seed {seed}", seed),
    }
    lp = load_profile(profile, set_ or [], options)
    if lp.profile.plant.kind != "can" and (emulate or interface or channel):
        raise HilctlError(f"{lp.source}: --emulate, --interface and --channel need a CAN profile "
                          "(plant.kind: can), e.g. --profile canbus")
    experiments = [Experiment(lp, name, emulate, interface, channel) for name in lp.profile.controllers]
    checkpoint()  # a Ctrl-C while the kernels loaded may have been swallowed: the run must not start
    writable_log_dir(lp)  # after every other check, so bad input leaves no folder; before the bus opens
    from hilctl.jit import cache_is_cold

    if cache_is_cold():
        console.print("[dim]First run after installing: compiling the control kernels (≈ 10 s, once).[/dim]")
    _stop_on(signal.SIGTERM, signal.SIGHUP)
    faulted, results = False, []
    for exp in experiments:
        checkpoint()
        if exp.on_can:
            _preflight(exp, yes)
        with _progress_bar() as bar:
            task = bar.add_task(f"{shown(lp.source.stem)} · {exp.controller}", total=exp.n_cycles, sim=0.0)
            result = exp.run(lambda k, task=task, dt=exp.dt: bar.update(task, completed=k, sim=k * dt))
        _print_summary(result)
        if result.outcome.interrupted:
            _signals["seen"], _signals["said"] = None, True  # handled: the run stopped and said so
            raise typer.Exit(130)
        faulted |= result.outcome.fault
        results.append(result)
    if len(results) > 1:
        _compare_after_run(results)
    if faulted:
        raise typer.Exit(1)


def _compare_after_run(results) -> None:
    """A profile with several strategies ends with their comparison, figures beside the logs."""
    from hilctl.log import read_log
    from hilctl.report import analyse

    datas = [read_log(r.log_path) for r in results]
    first = results[0].log_path
    folder = first.parent / f"{first.stem.rsplit('-' + results[0].controller, 1)[0]}-compare"
    console.rule("comparison")
    _show_comparison(datas, [analyse(d) for d in datas], None, None, folder)


def _stop_on(*signals: signal.Signals) -> None:
    """These signals end a run like Ctrl-C: the loop stops, the log is closed with the reason. SIGHUP too:
    a closed terminal or a dropped ssh session must not kill hilctl with the motors enabled."""
    for signum in signals:
        signal.signal(signum, _terminate)


def _terminate(signum, frame) -> None:
    _signals["seen"] = signal.Signals(signum).name
    raise KeyboardInterrupt(_signals["seen"])


def _progress_bar():
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TaskProgressColumn(),
        TextColumn("t = {task.fields[sim]:.2f} s"),
        TimeElapsedColumn(),
        console=console,
    )


def _preflight(exp, yes: bool) -> None:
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


def _load_report(path: Path, transient: float | None, band: float):
    from hilctl.log import read_log
    from hilctl.report import analyse

    log = read_log(path)
    for warning in log.warnings:
        err_console.print(f"hilctl: warning: {plain(warning)}", markup=False, highlight=False, soft_wrap=True)
    return log, analyse(log, transient, band)


def finite_json(value):
    """JSON has no NaN or Infinity (Python's json writes them, and strict readers refuse the file):
    a number that is not finite is null, wherever it sits."""
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(v) for v in value]
    return value


def _write_json(target: str, data: dict) -> None:
    import json

    text = json.dumps(finite_json(data), indent=2, ensure_ascii=False, allow_nan=False, default=str)
    if target == "-":
        sys.stdout.write(text + "\n")
        return
    try:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        Path(target).write_text(text + "\n", encoding="utf-8")
    except OSError as exc:
        raise HilctlError(f"cannot write {plain(target)}: {exc.strerror}") from None
    console.print(f"metrics: [bold]{shown(target)}[/bold]", soft_wrap=True)


def _figures(write, plot: Path, json_out: str | None) -> None:
    """Write figures into `plot`; a folder that cannot be made or written is one line. With the JSON on
    standard output, the line naming the figures goes to stderr, so the JSON stays valid."""
    if plot.exists() and not plot.is_dir():
        raise HilctlError(f"--plot {plain(plot)}: is a file, not a folder")
    try:
        paths = write()
    except OSError as exc:
        why = exc.strerror or str(exc)
        raise HilctlError(f"--plot {plain(plot)}: cannot write figures there: {why}") from None
    if paths:
        where = err_console if json_out == "-" else console
        where.print(f"figures in [bold]{shown(paths[0].parent)}[/bold]: {shown(', '.join(p.name for p in paths))}",
                    soft_wrap=True)


TRANSIENT_HELP = "Start of the 'after the transient' figures in s (default: the run's profile, transient_s)."
BAND_HELP = "Fixed band for the second settling time, in rad."
JSON_HELP = "Write the metrics as JSON to this file ('-' for standard output); keys in the README."
PLOT_HELP = "Write PNG figures (tracking, error, torque, disturbance, error bars) into this folder."


@app.command()
@interruptible
def report(
    log: Path = typer.Argument(..., help="A run log (.mcap) written by `hilctl run`, or a sweep's folder."),
    json_out: str | None = typer.Option(None, "--json", metavar="FILE", help=JSON_HELP),
    plot: Path | None = typer.Option(None, "--plot", metavar="DIR", help=PLOT_HELP),
    transient: float | None = typer.Option(None, "--transient", min=0.0, help=TRANSIENT_HELP),
    band: float = typer.Option(1e-3, "--band", min=0.0, help=BAND_HELP),
    metric: str | None = typer.Option(None, "--metric", help="Sweeps: the metric summarised (default "
                                                             "mean_abs_e_after; the keys of `report --json`)."),
    joint: str | None = typer.Option(None, "--joint", help="Sweeps: one number per point from the metric's "
                                                           "joints: mean (default), max, or a joint's number or name."),
) -> None:
    """Error, torque, observer and timing statistics of one run, per joint; or, for a sweep's folder,
    each strategy and parameter set over its seeds (mean ± std, worst case), the best point and figures."""
    from hilctl.sweep_report import is_sweep

    if is_sweep(log):
        if transient is not None:
            raise HilctlError("--transient applies to a log; a sweep's metrics use each point's transient_s")
        _report_sweep(log, metric or "mean_abs_e_after", joint or "mean", json_out, plot)
        return
    if metric is not None or joint is not None:
        raise HilctlError(f"--metric and --joint apply to a sweep's folder; {log} is not one")
    from hilctl.render import report_view

    data, rep = _load_report(log, transient, band)
    if json_out != "-":
        console.print(report_view(rep))
    if json_out is not None:
        _write_json(json_out, rep.to_json())
    if plot is not None:
        from hilctl.plots import report_figures

        _figures(lambda: report_figures(data, plot, rep.error_reference, rep.transient_s), plot, json_out)


def _report_sweep(folder: Path, metric: str, joint: str, json_out: str | None, plot: Path | None) -> None:
    from hilctl.sweep_report import figures, summarise, summary_view

    summary = summarise(folder, metric, joint)
    if json_out != "-":
        console.print(summary_view(summary))
    if json_out is not None:
        _write_json(json_out, summary.to_json())
    if plot is not None:
        _figures(lambda: figures(summary, plot), plot, json_out)


@app.command()
@interruptible
def compare(
    logs: list[Path] = typer.Argument(..., help="Two or more run logs (.mcap)."),
    baseline: str | None = typer.Option(
        None, "--baseline", "-b", help="The run the others are measured against: one of the LOGS, or its "
                                       "controller name (default: the first)."),
    json_out: str | None = typer.Option(None, "--json", metavar="FILE", help=JSON_HELP),
    plot: Path | None = typer.Option(None, "--plot", metavar="DIR", help=PLOT_HELP),
    transient: float | None = typer.Option(None, "--transient", min=0.0, help=TRANSIENT_HELP),
    band: float = typer.Option(1e-3, "--band", min=0.0, help=BAND_HELP),
) -> None:
    """Runs side by side, per joint, with the % improvement of each over a baseline (the paper's Table 2)."""
    if len(logs) < 2:
        raise HilctlError("compare needs at least two logs")
    loaded = [_load_report(path, transient, band) for path in logs]
    _show_comparison([d for d, _ in loaded], [r for _, r in loaded], baseline, json_out, plot)


def _show_comparison(datas, reports, baseline: str | None, json_out: str | None, plot: Path | None) -> None:
    from hilctl.render import comparison_view
    from hilctl.report import compare as compare_runs
    from hilctl.report import unique_labels

    labels = unique_labels(reports)
    index = 0
    if baseline is not None:
        matches = [i for i, r in enumerate(reports)
                   if baseline in (labels[i], r.label) or Path(baseline).resolve() == Path(r.path).resolve()]
        if len(matches) != 1:
            raise HilctlError(f"--baseline {plain(baseline)}: matches {len(matches)} of the runs; give one of "
                              f"{plain(', '.join(labels))} or its log path")
        index = matches[0]
    comp = compare_runs(reports, index)
    if json_out != "-":
        console.print(comparison_view(comp))
    if json_out is not None:
        _write_json(json_out, comp.to_json())
    if plot is not None:
        from hilctl.plots import compare_figures

        runs = list(zip(comp.labels, datas, strict=True))
        _figures(lambda: compare_figures(runs, plot, reports[0].error_reference, reports[0].transient_s), plot,
                 json_out)


@app.command()
@interruptible
def sweep(
    sweep_file: Path | None = typer.Argument(None, help="A sweep file (YAML): profile, controllers, seeds, set, "
                                                        "grid, random. Options below add to it or replace it."),
    profile: str | None = typer.Option(None, "--profile", "-p", help="Profile name or YAML path (default sim)."),
    set_: list[str] | None = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override a profile key "
                                                                                  "for every point (repeatable)."),
    grid: list[str] | None = typer.Option(
        None, "--grid", metavar="KEY=V1,V2,…",
        help="Sweep a profile key over these values (YAML, comma-separated; repeatable: the grid is the product)."),
    random_: list[str] | None = typer.Option(
        None, "--random", metavar="KEY=DIST", help="Sample a key at random: uniform:LO:HI, loguniform:LO:HI or "
                                                   "int:LO:HI (repeatable; each sample draws every key)."),
    samples: int | None = typer.Option(None, "--samples", min=1, help="Random samples (default 10)."),
    sample_seed: int | None = typer.Option(None, "--sample-seed", min=0, help="Seed of the random samples "
                                                                              "(default 0)."),
    seeds: str | None = typer.Option(None, "--seeds", help="Noise seeds of every point: N (0…N−1), A..B or a,b,c "
                                                           "(default: the profile's seed)."),
    controller: list[str] | None = typer.Option(None, "--controller", "-c", help="Strategies to sweep "
                                                "(repeatable; default: the profile's controllers)."),
    duration: float | None = typer.Option(None, "--duration", help="Run length of every point in s."),
    no_logs: bool = typer.Option(False, "--no-logs", help="Metrics only: keep each point's cycles in memory "
                                                          "instead of writing its MCAP log (same numbers)."),
    backend: str = typer.Option("local", "--backend", help="local (worker processes) or dask (Dask distributed: "
                                                           "a local cluster, or the scheduler at --address)."),
    workers: int | None = typer.Option(None, "--workers", "-j", min=1, help="Worker processes (default: every "
                                                                            "core); not used with --address."),
    address: str | None = typer.Option(None, "--address", help="Dask scheduler, e.g. tcp://10.0.0.5:8786."),
    out: Path | None = typer.Option(None, "--out", "-o", help="The sweep's folder (default: "
                                                              "<log.dir>/sweep-<profile>-<id>)."),
    max_points: int = typer.Option(2000, "--max-points", min=1, help="Refuse a sweep of more points than this."),
) -> None:
    """Run a profile over a grid or random samples of its keys, each strategy and many seeds: one row per
    point in the folder's results.csv, written as points finish. Running the same sweep again skips the
    points already finished. `hilctl report FOLDER` summarises it."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from hilctl.sweep import default_workers, estimate_s, open_folder, plan, run_sweep, spec_from
    from hilctl.sweep_report import summarise, summary_view

    if backend not in ("local", "dask"):
        raise HilctlError(f"--backend {backend}: expected local or dask")
    if address is not None and backend != "dask":
        raise HilctlError("--address needs --backend dask")
    spec = spec_from(sweep_file, profile, set_ or [], grid or [], random_ or [], samples, sample_seed, seeds,
                     controller, duration)
    plan_ = plan(spec, max_points)
    folder = open_folder(plan_, out, no_logs)
    todo = len(plan_.points) - len(folder.finished)
    n_workers = min(workers or default_workers(), todo)
    where = f"Dask scheduler at {plain(address)}" if address else f"{backend} backend, {n_workers} workers"
    eta = estimate_s(plan_, todo, n_workers)
    console.print(f"sweep [bold]{shown(folder.path)}[/bold]: {len(plan_.points)} points"
                  + (f", {len(folder.finished)} already finished" if folder.finished else "")
                  + (f"; {where}; about {_duration_text(eta)} on an idle machine" if todo
                     else ": nothing left to run"), highlight=False, soft_wrap=True)
    signal.signal(signal.SIGTERM, _terminate)
    checkpoint()
    if todo == 0:
        console.print(summary_view(summarise(folder.path)))
        return
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]}"), TimeElapsedColumn())
    with Progress(*columns, console=console) as bar:
        task = bar.add_task(f"sweep {plan_.id}", total=todo, rate="")
        started, simulated = time.perf_counter(), [0.0]

        def done(point, result) -> None:
            simulated[0] += result.simulated_s
            bar.update(task, advance=1, rate=f"{simulated[0] / (time.perf_counter() - started):.1f} sim s/s")

        try:
            outcome = run_sweep(plan_, folder, no_logs, backend, workers, address, done)
        except KeyboardInterrupt:
            bar.stop()
            err_console.print(f"hilctl: sweep interrupted; the points finished are kept in {plain(folder.path)}: "
                              "run the same command again to resume", markup=False, highlight=False, soft_wrap=True)
            _signals["seen"], _signals["said"] = None, True
            raise typer.Exit(130) from None
    console.print(f"{outcome.ran} points run ({outcome.faulted} stopped by a fault), {outcome.simulated_s:.1f} "
                  f"simulated s in {outcome.wall_s:.1f} s wall; "
                  f"table: [bold]{shown(folder.path / 'results.csv')}[/bold]",
                  highlight=False, soft_wrap=True)
    console.print(summary_view(summarise(folder.path)))


def _duration_text(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


@app.command()
@interruptible
def emulate(
    profile: str = typer.Option("canbus", "--profile", "-p", help="A CAN profile: its driver, IDs and arm."),
    set_: list[str] | None = typer.Option(None, "--set", metavar="KEY=VALUE", help="Override any profile key."),
    interface: str = typer.Option(
        "socketcand", "--interface",
        help="python-can interface: socketcand (a server on 127.0.0.1, no kernel CAN needed) or e.g. socketcan."),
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
    from hilctl.emulator import serve
    from hilctl.profile import load_profile

    lp = load_profile(profile, set_ or [])
    _stop_on(signal.SIGTERM, signal.SIGHUP)
    served = ServedArm(lp, interface, channel or lp.profile.bus.channel, port=port)
    try:
        console.print(plain(f"emulating the {lp.profile.driver.name} arm of profile {lp.source.stem} on "
                            f"{served.describe()} — Ctrl-C to stop"), markup=False, highlight=False)
        if interface == "socketcand":
            where = "" if served.port == lp.profile.bus.port else f" --set bus.port={served.port}"
            console.print(plain(f"connect with: hilctl run -p {profile} --interface socketcand{where}"),
                          markup=False, highlight=False)
        served.arm.start()
        serve(served.server, served.bus, threading.Event())
    except KeyboardInterrupt:
        _signals["seen"] = None  # the way this command ends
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


class OneLineFormatter(logging.Formatter):
    """A warning from a driver or a library as one line on stderr: an exception's type and message,
    never its traceback (the stop sequence logs what it could not do and goes on)."""

    def format(self, record: logging.LogRecord) -> str:
        text = f"hilctl: {record.levelname.lower()}: {record.getMessage()}"
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            text += f" ({type(exc).__name__}: {exc})"
        return " ".join(text.split("\n"))


def _log_to_stderr() -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(OneLineFormatter())
    logging.basicConfig(level=logging.WARNING, handlers=[handler], force=True)


class _GuardedStream:
    """stdout that never raises: a closed pipe (`| head`), /dev/full or a reader gone away must not end a
    run or a report with a traceback (or, on a CAN run's progress bar, mid-run). The first failure is
    kept and said once at the end, on stderr."""

    def __init__(self, stream):
        self._stream, self.failed = stream, None

    def write(self, text: str) -> int:
        if self.failed is None:
            try:
                return self._stream.write(text)
            except (OSError, ValueError) as exc:
                self.failed = exc
        return len(text)

    def flush(self) -> None:
        if self.failed is None:
            try:
                self._stream.flush()
            except (OSError, ValueError) as exc:
                self.failed = exc

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _guard_output() -> _GuardedStream:
    for stream in (sys.stdout, sys.stderr):
        try:  # an ASCII-only locale: τ, ·, ≈ are replaced, never a UnicodeEncodeError after a run
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError, OSError):
            pass
    guarded = sys.stdout if isinstance(sys.stdout, _GuardedStream) else _GuardedStream(sys.stdout)
    sys.stdout = guarded
    return guarded


def _on_sigint(signum, frame) -> None:
    _signals["seen"] = "SIGINT"
    raise KeyboardInterrupt("SIGINT")


def _internal_error(exc: BaseException) -> int:
    """One line for people and the traceback in a file for a bug report; HILCTL_RAISE_INTERNAL_ERRORS
    (the test suite sets it) lets it through instead, so that no internal error passes a test."""
    import tempfile
    import time
    import traceback

    from hilctl.safeio import create_exclusive

    if os.environ.get(INTERNAL_ERRORS_RAISE):
        raise exc
    path = Path(tempfile.gettempdir()) / f"hilctl-internal-error-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.txt"
    try:
        with create_exclusive(path, 0o600) as f:
            f.write("".join(traceback.format_exception(exc)).encode("utf-8", "backslashreplace"))
        where = f"details in {path}"
    except OSError as write_exc:
        where = f"no details saved ({path}: {write_exc.strerror})"
    first = (str(exc).strip().splitlines() or [""])[0][:200]
    err_console.print(plain(f"hilctl: internal error: {type(exc).__name__}" + (f": {first}" if first else "")
                            + f", {where}"), markup=False, highlight=False, soft_wrap=True)
    return 1


def main() -> None:
    _log_to_stderr()
    logging.captureWarnings(True)  # a library's warning is one line through the formatter, not raw
    stdout = _guard_output()
    signal.signal(signal.SIGINT, _on_sigint)
    _signals["seen"], _signals["said"] = None, False
    code = 0
    try:
        app()  # Click's standalone mode: usage errors, typer.Exit and Abort end in SystemExit
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if code == 130:
            _say_interrupted()  # Typer turns a Ctrl-C while it parses into a silent exit 130
    except HilctlError as exc:
        err_console.print(f"hilctl: error: {plain(exc)}", markup=False, highlight=False, soft_wrap=True)
        code = exc.exit_code
    except KeyboardInterrupt:
        # A run in progress catches Ctrl-C itself and closes its log; this is Ctrl-C anywhere else.
        _say_interrupted()
        code = 130
    except Exception as exc:
        code = _internal_error(exc)
    # From here on a Ctrl-C is noted, not raised: an exception in the last flushes, or in the interpreter's
    # shutdown, would be a traceback and an exit by the signal (-2) after work that is done.
    signal.signal(signal.SIGINT, lambda signum, frame: _signals.update(seen="SIGINT"))
    stdout.flush()
    if stdout.failed is not None:
        # Point fd 1 at /dev/null: the interpreter flushes stdout again when it exits.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.__stdout__.fileno())
        os.close(devnull)
        why = getattr(stdout.failed, "strerror", None) or str(stdout.failed)
        err_console.print(f"hilctl: error: cannot write to standard output ({why}); what was printed there is "
                          "lost", markup=False, highlight=False, soft_wrap=True)
        code = code or 1
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if _signals["seen"] is not None and code in (0, 130):
        _say_interrupted()
        code = 130
    sys.exit(code)
