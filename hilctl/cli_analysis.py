"""`hilctl report`, `compare`, `replay`, `sweep` and `identify`: commands over logs and many runs."""

from __future__ import annotations

import signal
from pathlib import Path

import typer

from hilctl.cli_app import (
    BackendName,
    ObserverName,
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
    terminate,
    write_figures,
    write_json,
)
from hilctl.errors import HilctlError
from hilctl.registry import JOINT_AGGREGATES, SWEEP_BACKENDS, listed
from hilctl.text import plain, shown


def _load_report(path: Path, transient: float | None, band: float):
    from hilctl.log_reader import read_log
    from hilctl.report import analyse

    log = read_log(path)
    for warning in log.warnings:
        err_console.print(f"hilctl: warning: {plain(warning)}", markup=False, highlight=False, soft_wrap=True)
    return log, analyse(log, transient, band)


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
                                                             "mean_abs_e_after, for a replay sweep "
                                                             "rms_d_error_after; the keys of `report --json`)."),
    # Not a choice: a joint's number or name is the sweep's robot's, known only once its folder is read.
    joint: str | None = typer.Option(
        None, "--joint", metavar="|".join([*JOINT_AGGREGATES, "N", "NAME"]),
        help=f"Sweeps: one number per point from the metric's joints: {', '.join(JOINT_AGGREGATES)}, or a joint's "
             "number or name (default: mean)."),
) -> None:
    """Error, torque, observer and timing statistics of one run, per joint; or, for a sweep's folder,
    each strategy and parameter set over its seeds (mean ± std, worst case), the best point and figures."""
    from hilctl.sweep_report import is_sweep

    if is_sweep(log):
        if transient is not None:
            raise HilctlError("--transient applies to a log; a sweep's metrics use each point's transient_s")
        _report_sweep(log, metric, joint or "mean", json_out, plot)
        return
    if metric is not None or joint is not None:
        raise HilctlError(f"--metric and --joint apply to a sweep's folder; {log} is not one")
    from hilctl.render import report_view

    data, rep = _load_report(log, transient, band)
    if json_out != "-":
        console.print(report_view(rep))
    if json_out is not None:
        write_json(json_out, rep.to_json())
    if plot is not None:
        from hilctl.plots import report_figures

        write_figures(lambda: report_figures(data, plot, rep.error_reference, rep.transient_s), plot, json_out)


def _report_sweep(folder: Path, metric: str | None, joint: str, json_out: str | None, plot: Path | None) -> None:
    from hilctl.sweep_report import figures, summarise, summary_view

    summary = summarise(folder, metric, joint)
    env = None
    if summary.manifest.get("draws"):  # a Monte Carlo over the model: its robustness envelopes too
        from hilctl.robustness import envelope_figure, envelope_view, envelopes

        env = envelopes(folder, joint)
        draws = len(summary.manifest["seeds"])
    if json_out != "-":
        console.print(summary_view(summary))
        if env is not None:
            console.print(envelope_view(env, joint, draws))
    if json_out is not None:
        data = summary.to_json()
        if env is not None:
            data["robustness"] = {m: [e.to_json() for e in rows] for m, rows in env.items()}
        write_json(json_out, data)
    if plot is not None:
        def draw() -> list:
            return figures(summary, plot) + ([] if env is None else [envelope_figure(env, joint, draws, plot)])

        write_figures(draw, plot, json_out)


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
    show_comparison([d for d, _ in loaded], [r for _, r in loaded], baseline, json_out, plot)


@app.command()
@interruptible
def replay(
    log: Path = typer.Argument(..., help="A run log (.mcap) of `hilctl run`, simulated or from a bus."),
    observer: ObserverName | None = typer.Option(None, "--observer", help="The observer to replay (default: the "
                                                                          "run's; auto: its strategy's own)."),
    set_: list[str] | None = typer.Option(
        None, "--set", metavar="KEY=VALUE",
        help="Override a key of the run's profile, e.g. --set observer.kalman.omega0=80 (repeatable)."),
    controller: StrategyName | None = typer.Option(
        None, "--controller", "-c", help="Also the torque this strategy would have commanded on the replayed "
                                         "estimates, open loop (default: the run's own)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="The new log (default: beside LOG, "
                                                             "NAME-replay-OBSERVER-CONTROLLER.mcap)."),
) -> None:
    """Re-run an observer over a recorded run: its measured positions and the torques it applied, paired
    as the run paired them (on a bus the measured state lags one command). Writes a new log with the same
    cycle layout, naming the source log and its hash; report and compare read it like any other."""
    from hilctl.replay import replay as replay_run

    result = replay_run(log, set_ or [], name_of(observer), name_of(controller), out)
    meta = result.replayed.metadata
    speed = result.simulated_s / result.wall_s if result.wall_s > 0 else float("inf")
    console.print(f"replayed {result.cycles} cycles ({result.simulated_s:.2f} s of run) through "
                  f"{shown(meta['observer'])} and {shown(meta['controller'])} (open loop) in {result.wall_s:.2f} s: "
                  f"{speed:.0f}× real time", soft_wrap=True, highlight=False)
    console.print(f"log: [bold]{shown(result.log_path)}[/bold]", soft_wrap=True)


def _first_point_profile(spec):
    """The profile of a sweep's first strategy with its --set overrides, as a guide to the kernels its
    points compile; None where it does not load (planning then says why, in its own words)."""
    from hilctl.profile import load_profile

    try:
        lp = load_profile(spec.profile, spec.sets)
    except HilctlError:
        return None
    if spec.controllers:
        lp.profile.controllers = list(spec.controllers)
    return lp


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
    controller: list[StrategyName] | None = typer.Option(None, "--controller", "-c", help="Strategies to sweep "
                                                          "(repeatable; default: the profile's controllers)."),
    duration: float | None = typer.Option(None, "--duration", help="Run length of every point in s."),
    no_logs: bool = typer.Option(False, "--no-logs", help="Metrics only: keep each point's cycles in memory "
                                                          "instead of writing its MCAP log (same numbers)."),
    backend: BackendName = typer.Option("local", "--backend", help=listed(f"{name} ({what})" for name, what
                                                                          in SWEEP_BACKENDS.items()) + "."),
    workers: int | None = typer.Option(None, "--workers", "-j", min=1, help="Worker processes (default: every "
                                                                            "core); not used with --address."),
    address: str | None = typer.Option(None, "--address", help="Dask scheduler, e.g. tcp://10.0.0.5:8786."),
    out: Path | None = typer.Option(None, "--out", "-o", help="The sweep's folder (default: "
                                                              "<log.dir>/sweep-<profile>-<id>)."),
    max_points: int = typer.Option(2000, "--max-points", min=1, help="Refuse a sweep of more points than this."),
    replay: Path | None = typer.Option(None, "--replay", metavar="LOG", help="Tune an observer on a recorded run: "
                                       "every point replays LOG (hilctl replay) under its values; ranked by "
                                       "estimation error."),
) -> None:
    """Run a profile over a grid or random samples of its keys, each strategy and many seeds: one row per
    point in the folder's results.csv, written as points finish. Running the same sweep again skips the
    points already finished. `hilctl report FOLDER` summarises it."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from hilctl.sweep import default_workers, run_sweep, start_local_workers, stop_local_workers
    from hilctl.sweep_folder import open_folder
    from hilctl.sweep_plan import estimate_s, plan
    from hilctl.sweep_report import summarise, summary_view
    from hilctl.sweep_spec import spec_from

    backend, controller = name_of(backend), name_of(controller)
    if address is not None and backend != "dask":
        raise HilctlError("--address needs --backend dask")
    spec = spec_from(sweep_file, profile, set_ or [], grid or [], random_ or [], samples, sample_seed, seeds,
                     controller, duration)
    # Local workers start now: their start-up (a second or so each) overlaps the planning.
    pool = None if replay is not None or backend != "local" else start_local_workers(
        workers or default_workers(), spec.profile, spec.sets)
    try:
        if replay is not None:
            from hilctl.replay_sweep import plan_replay

            if profile is not None:
                raise HilctlError("--replay takes the recording's own profile: drop --profile")
            plan_ = plan_replay(spec, replay, max_points)
        else:
            # Planning builds each point's Experiment: the first compiles the kernels.
            with compiled_on_two_cores(_first_point_profile(spec), leave_stretches=True):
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
        signal.signal(signal.SIGTERM, terminate)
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
                outcome = run_sweep(plan_, folder, no_logs, backend, workers, address, done, pool)
            except KeyboardInterrupt:
                bar.stop()
                err_console.print(f"hilctl: sweep interrupted; the points finished are kept in {plain(folder.path)}: "
                                  "run the same command again to resume", markup=False, highlight=False, soft_wrap=True)
                interrupt_state["seen"], interrupt_state["said"] = None, True
                raise typer.Exit(130) from None
        console.print(f"{outcome.ran} points run ({outcome.faulted} stopped by a fault), {outcome.simulated_s:.1f} "
                      f"simulated s in {outcome.wall_s:.1f} s wall; "
                      f"table: [bold]{shown(folder.path / 'results.csv')}[/bold]",
                      highlight=False, soft_wrap=True)
        console.print(summary_view(summarise(folder.path)))
    finally:
        if pool is not None:
            stop_local_workers(pool)


def _duration_text(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
