"""The `hilctl` command line. Thin: parse, load the profile, call one library function, render.

Heavy modules (numpy, Pinocchio, mcap) are imported inside the commands so `hilctl --help` is quick.
"""

from __future__ import annotations

import signal
import sys

import typer
from rich.console import Console
from rich.table import Table

from hilctl.errors import HilctlError

app = typer.Typer(
    help="Trajectory-tracking experiments (EKF-ESO + NFTSMC) on a six-axis arm, simulated or over CAN.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)


@app.command()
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
) -> None:
    """Run the profile's experiment: one run and one MCAP log (logs/) per strategy, then a summary."""
    from hilctl.experiment import Experiment
    from hilctl.profile import load_profile

    options = {
        "duration_s": (f"--duration {duration}", duration),
        "controllers": (f"--controller {controller}", None if controller is None else [controller]),
        "seed": (f"--seed {seed}", seed),
    }
    lp = load_profile(profile, set_ or [], options)
    experiments = [Experiment(lp, name) for name in lp.profile.controllers]
    signal.signal(signal.SIGTERM, _terminate)
    faulted = False
    for exp in experiments:
        with _progress_bar() as bar:
            task = bar.add_task(f"{lp.source.stem} · {exp.controller}", total=exp.n_cycles, sim=0.0)
            result = exp.run(lambda k, task=task, dt=exp.dt: bar.update(task, completed=k, sim=k * dt))
        _print_summary(result)
        if result.outcome.interrupted:
            raise typer.Exit(130)
        faulted |= result.outcome.fault
    if faulted:
        raise typer.Exit(1)


def _terminate(signum, frame) -> None:
    """SIGTERM ends a run like Ctrl-C: the loop stops, the log is closed with the reason."""
    raise KeyboardInterrupt("SIGTERM")


def _progress_bar():
    from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TaskProgressColumn(),
        TextColumn("{task.fields[sim]:.2f} s simulated"),
        TimeElapsedColumn(),
        console=console,
    )


def _print_summary(result) -> None:
    import numpy as np

    s = result.summary
    truth = "true" if result.with_truth else "measured"
    table = Table(
        title=f"{result.profile_name} · {result.controller} (observer {result.observer}) · "
              f"{result.simulated_s:.2f} s in {result.wall_s:.2f} s wall",
        title_justify="left",
        caption=f"e = q_d − q ({truth} q); 'after' = t ≥ {result.transient_s:g} s",
        caption_justify="left",
    )
    table.add_column("joint", no_wrap=True)
    for header in ("RMS e\nmrad", "max |e|\nmrad", "mean |e|\nafter, mrad", "RMS τ\nN·m", "peak |τ|\nN·m"):
        table.add_column(header, justify="right")
    for i, name in enumerate(result.joint_names):
        after = s.mean_e_after[i]
        table.add_row(
            f"{i + 1} {name.removesuffix('_joint')}",
            f"{s.rms_e[i] * 1e3:.3f}",
            f"{s.max_e[i] * 1e3:.3f}",
            "—" if np.isnan(after) else f"{after * 1e3:.3f}",
            f"{s.rms_tau[i]:.2f}",
            f"{s.peak_tau[i]:.2f}",
        )
    console.print(table)
    console.print(f"log: [bold]{result.log_path}[/bold] ({result.outcome.cycles} cycles)")
    if result.outcome.fault:
        err_console.print(f"[red]run stopped: {result.outcome.reason}[/red]", highlight=False)


@app.command()
def profiles() -> None:
    """List the profiles hilctl can find (./profiles first, then the ones it ships), one line each."""
    from pathlib import Path

    import yaml

    from hilctl.profile import shipped_profiles

    found = dict(shipped_profiles())
    local = Path("profiles")
    if local.is_dir():
        found.update({p.stem: p for p in sorted(local.glob("*.yaml"))})
    table = Table(box=None, show_header=False)
    for name in sorted(found):
        try:
            description = (yaml.safe_load(found[name].read_text(encoding="utf-8")) or {}).get("description", "")
        except (OSError, yaml.YAMLError, AttributeError):
            description = "(unreadable)"
        table.add_row(f"[bold]{name}[/bold]", str(description))
    console.print(table)


def main() -> None:
    try:
        app()
    except HilctlError as exc:
        err_console.print(f"hilctl: error: {exc}", markup=False, highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        # A run in progress catches Ctrl-C itself and closes its log; this is Ctrl-C anywhere else.
        err_console.print("hilctl: interrupted", highlight=False)
        sys.exit(130)
