"""`hilctl identify`: the runs with their progress and preflight, the validation table, the figure and the
nominal-model file."""

from __future__ import annotations

import signal
from pathlib import Path

import typer

from hilctl.cli_app import (
    RunProgress,
    app,
    checkpoint,
    compiled_on_two_cores,
    console,
    err_console,
    interrupt_state,
    interruptible,
    stop_on,
)
from hilctl.cli_run import preflight
from hilctl.errors import HilctlError
from hilctl.text import shown


@app.command()
@interruptible
def identify(
    profile: str = typer.Option("sim", "--profile", "-p", help="Profile name (see `hilctl profiles`) or a YAML path."),
    out: Path = typer.Option(Path("identified.yaml"), "--out", "-o",
                             help="The nominal-model file to write (name it in a profile as robot.nominal)."),
    set_: list[str] | None = typer.Option(
        None, "--set", metavar="KEY=VALUE", help="Override any profile key, e.g. --set identify.period_s=5."),
    emulate: bool = typer.Option(False, "--emulate", help="CAN profiles: against an emulated arm (as hilctl run)."),
    yes: bool = typer.Option(False, "--yes", "-y", help="CAN profiles: consent to enabling torque without "
                                                       "the interactive prompt (the preflight still runs)."),
) -> None:
    """Identify the arm's nominal model: a Fourier-series excitation run and a validation run under the
    computed-torque PD (the same loop and logs as `hilctl run`), base inertial parameters with friction
    and armature by weighted least squares, a physical-consistency check, the validation table, and a
    nominal-model file plus a figure of predicted against measured torque (FILE-validation.png).

    The excitation starts and ends at rest at plant.q0, where the arm must stand; on a CAN profile each
    run has the preflight and, on any bus but an emulated arm's, asks before enabling torque."""
    identify_command(profile, out, set_ or [], emulate, yes)


def identify_command(profile: str, out: Path, set_: list[str], emulate: bool, yes: bool) -> None:
    import numpy as np

    from hilctl import identify as ident
    from hilctl.experiment import writable_log_dir
    from hilctl.log_reader import read_log
    from hilctl.nominal import dump_nominal
    from hilctl.plots import torque_prediction_figure
    from hilctl.profile import load_profile
    from hilctl.render import identification_table

    lp = load_profile(profile, set_)
    if not out.parent.is_dir() or out.is_dir():  # said now, not after the runs
        why = "is a directory" if out.is_dir() else f"its folder {out.parent} does not exist"
        raise HilctlError(f"--out {out}: {why}")
    if lp.profile.plant.kind != "can" and emulate:
        raise HilctlError(f"{lp.source}: --emulate needs a CAN profile (plant.kind: can), e.g. --profile canbus")
    console.print("designing the excitation …")
    plan = ident.plan(lp)
    console.print(f"excitation: {plan.lp.profile.identify.harmonics} harmonics, period "
                  f"{plan.lp.profile.identify.period_s:g} s × {plan.lp.profile.identify.periods}; "
                  f"{plan.base.count} base parameters; cond(Y_b) = {plan.excitation.condition:.1f}")
    runs = (("identify", plan.lp, plan.excitation.trajectory), ("validate", plan.lp_validation,
                                                                plan.validation.trajectory))
    with compiled_on_two_cores(plan.lp):
        experiments = [(what, ident.experiment(run_lp, traj, emulate, None, None)) for what, run_lp, traj in runs]
    checkpoint()
    writable_log_dir(lp)
    stop_on(signal.SIGTERM, signal.SIGHUP)
    logs = []
    for what, exp in experiments:
        checkpoint()
        if exp.plant_kind.on_bus:
            preflight(exp, yes)
        with RunProgress(f"{lp.source.stem} · {what}", exp.n_cycles, exp.dt) as progress:
            result = ident.run_logged(exp, what, progress.update)
            progress.update(result.outcome.cycles)
        console.print(f"log: [bold]{shown(result.log_path)}[/bold] ({result.outcome.cycles} cycles)", soft_wrap=True)
        if result.outcome.interrupted:
            interrupt_state["seen"], interrupt_state["said"] = None, True  # handled: the run stopped and said so
            err_console.print(f"[red]run stopped: {shown(result.outcome.reason)}[/red]", highlight=False,
                              soft_wrap=True)
            raise typer.Exit(130)
        logs.append(result.log_path)
    console.print("estimating …")
    identified = ident.estimate(plan, read_log(logs[0]), read_log(logs[1]))
    console.print(identification_table(identified))
    est, fit = identified.estimate, identified.fit
    relative = est.std / np.maximum(np.abs(est.beta), 1e-12)
    console.print(f"{plan.base.count} base parameters with their standard deviations in the file (median "
                  f"{100 * np.median(relative):.2g} % of the value); Coulomb smoothing v_c = "
                  f"{identified.coulomb_velocity:g} rad/s; "
                  + (f"projected onto consistent parameters (moved {fit.shift:.2f} σ RMS)" if fit.projected
                     else "physically consistent as estimated"))
    v = identified.validation
    figure = out.with_name(f"{out.stem}-validation.png")
    torque_prediction_figure(v.t, v.measured, {"identified": v.identified, "original": v.original},
                             list(plan.robot.joint_names), figure,
                             f"{shown(lp.source.stem)}: validation torque, measured and predicted")
    console.print(f"figure: [bold]{shown(figure)}[/bold]", soft_wrap=True)
    if identified.problems:
        raise HilctlError(f"the identified parameters are not physically consistent ({identified.problems[0]}"
                          f"{f' and {len(identified.problems) - 1} more' if len(identified.problems) > 1 else ''}); "
                          f"{out} not written")
    ident.write_text(out, dump_nominal(ident.document(identified, tuple(logs), lp)))
    console.print(f"nominal model: [bold]{shown(out)}[/bold] (use it with --set robot.nominal={shown(out)})",
                  soft_wrap=True)
