"""What every hilctl command shares: the Typer app the commands register on, the consoles, Ctrl-C and
signal handling, the progress bar and JSON output."""

from __future__ import annotations

import enum
import functools
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import typer
from rich.cells import cell_len, set_cell_size
from rich.console import Console
from typer.core import TyperGroup

import hilctl
from hilctl.errors import HilctlError
from hilctl.registry import CONTROLLERS, OBSERVER_KINDS, SWEEP_BACKENDS
from hilctl.text import plain, shown

try:  # Typer 0.22 and later carry their own click
    from typer._click.exceptions import NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover - older Typer, on click itself
    from click.exceptions import NoArgsIsHelpError, UsageError


class _Commands(TyperGroup):
    """A bad option or value is one line and exit 2, as every other bad input of hilctl's (Typer would
    print the usage and a panel); `hilctl` alone still shows the help."""

    def make_context(self, info_name, args, parent=None, **extra):
        try:  # hilctl's own options (`hilctl --bogus`, `hilctl --version=3`)
            return super().make_context(info_name, args, parent=parent, **extra)
        except UsageError as exc:
            raise _one_line(exc) from None

    def invoke(self, ctx):
        try:  # a command's options and arguments
            return super().invoke(ctx)
        except UsageError as exc:
            raise _one_line(exc) from None


def _one_line(exc: UsageError) -> Exception:
    if isinstance(exc, NoArgsIsHelpError):
        return exc
    where = exc.ctx.command_path if exc.ctx is not None else "hilctl"
    message = " ".join(exc.format_message().split()).replace("Value error, ", "")
    return HilctlError(plain(f"{message} (see {where} --help)"))


app = typer.Typer(
    cls=_Commands,
    help="Trajectory-tracking experiments (EKF-ESO + NFTSMC) on a six-axis arm, simulated or over CAN.",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
)
# No emoji codes: text such as "loguniform:-1:1" must print as typed, not as a thumbs-down.
console = Console(emoji=False)
err_console = Console(stderr=True, emoji=False)
interrupt_state = {"seen": None, "said": False}  # the last interrupting signal (even one a library swallowed); told?


def _print_version(value: bool) -> None:
    if value:
        console.print(f"hilctl {hilctl.__version__}", markup=False, highlight=False)
        raise typer.Exit()


@app.callback()
def _options(
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print hilctl's version and exit."),
) -> None:
    pass


def choices(name: str, names) -> type[enum.Enum]:
    """An enumeration of a registry's names: Typer lists it in --help, completes it in the shell and
    refuses any other value. Commands get its members; `.value` is the name."""
    return enum.Enum(name, {n: n for n in names}, type=str)


StrategyName = choices("StrategyName", CONTROLLERS)
ObserverName = choices("ObserverName", ("auto", *OBSERVER_KINDS))  # auto: the strategy's own
BackendName = choices("BackendName", SWEEP_BACKENDS)


def name_of(choice):
    """The name behind a member of `choices`; None, a name already, or a list of either, as names."""
    if isinstance(choice, (list, tuple)):
        return [name_of(c) for c in choice]
    return getattr(choice, "value", choice)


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
            say_interrupted()
            raise typer.Exit(130) from None
    return wrapper


@contextmanager
def compiled_on_two_cores(lp, leave_stretches: bool = False):
    """Around a command's first Experiment: on the first run after an install it says it compiles; and
    where there are two cores for it, a simulation whose first strategy has an observer compiles every
    other kernel in a second process meanwhile (hilctl.experiment.compile_beside), which ends with the
    block. lp: the command's profile (None: no second process).

    leave_stretches (`run`, `sweep`): where a simulation's compiled stretches (hilctl.sim_cycles) are not
    cached yet, the block's Experiments leave them out (it yields False, their compiled_cycles), so that
    their cycles run in the loop's Python, and a helper compiles them after the block, beside the run
    (≈ 10 s, once): a first run takes no longer than it did before them. A sweep's points take them up
    once they are cached. Without it (`identify`, whose reference is no sine) it yields True."""
    from hilctl.jit import cache_is_cold, stretches_cached

    sim = leave_stretches and lp is not None and lp.profile.plant.kind == "sim"
    cold = cache_is_cold()
    if not cold and (not sim or stretches_cached()):
        yield True
        return
    from hilctl.experiment import compile_beside, then_stretches

    helper = None
    if cold:
        console.print("[dim]First run after installing: compiling the control kernels and the dynamics "
                      "(≈ 15 s, once).[/dim]")
        if lp is not None and _helps(lp):
            helper = compile_beside(lp)
    leave = sim
    try:
        yield not leave
    except BaseException:
        leave = False
        raise
    finally:
        if leave and interrupt_state["seen"] is None:  # not after a Ctrl-C that a library swallowed
            then_stretches(helper or compile_beside(lp, stretches_only=True))
        elif helper is not None:
            helper.stdin.close()
            helper.kill()
            helper.wait()


def _helps(lp) -> bool:
    """A second compiling process shortens the first run: a simulation, an observer to compile beside it
    (without one, both would compile the same kernels), and a second core."""
    from hilctl.sweep import default_workers  # the cores this process may use

    p = lp.profile
    return p.plant.kind == "sim" and p.observer_for(p.controllers[0]) != "none" and default_workers() >= 2


def checkpoint() -> None:
    """Raise the interrupt that a library swallowed: nothing goes on after Ctrl-C."""
    if interrupt_state["seen"] is not None:
        raise KeyboardInterrupt(interrupt_state["seen"])


class InterruptNoted:
    """A stop condition (threading.Event's is_set) for a loop that runs until Ctrl-C: set once an interrupt
    has been noted, also one that Python could not raise (it landed in a finalizer, which swallows it)."""

    def is_set(self) -> bool:
        return interrupt_state["seen"] is not None


def say_interrupted() -> None:
    if not interrupt_state["said"]:
        interrupt_state["said"] = True
        err_console.print("hilctl: interrupted", markup=False, highlight=False)


def stop_on(*signals: signal.Signals) -> None:
    """These signals end a run like Ctrl-C: the loop stops, the log is closed with the reason. SIGHUP too:
    a closed terminal or a dropped ssh session must not kill hilctl with the motors enabled."""
    for signum in signals:
        signal.signal(signum, terminate)


def terminate(signum, frame) -> None:
    interrupt_state["seen"] = signal.Signals(signum).name
    raise KeyboardInterrupt(interrupt_state["seen"])


class RunProgress:
    """The progress line of a run: what runs, a bar, the share done, the run's time and the time elapsed.
    A thread redraws it twice a second on a terminal (elsewhere it is printed once, at the end) with plain
    string formatting, ≈ 20 µs a redraw. Rich's progress bar redrew ten times a second for ≈ 1.4 ms, all
    of it holding the interpreter the control loop needs: at 1 kHz, a late cycle every 100 ms."""

    REDRAW_S, WIDTH = 0.5, 40

    def __init__(self, description: str, total: int, dt: float):
        """description: plain text (not Rich markup)."""
        self.description, self.total, self.dt = plain(description), max(1, int(total)), dt
        self._k, self._started = 0, time.monotonic()
        self._color = console.is_terminal and console.color_system is not None and not console.no_color
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._redraw, name="hilctl progress", daemon=True)

    def update(self, k: int) -> None:
        """Cycles done: what the loop calls, every few cycles."""
        self._k = k

    def __enter__(self) -> RunProgress:
        if console.is_terminal:
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self._write(self._line())
        console.file.write("\n")

    def _redraw(self) -> None:
        while not self._stop.wait(self.REDRAW_S):
            self._write(self._line())

    def _write(self, text: str) -> None:
        out = console.file
        out.write(("\r" + text + "\x1b[K") if console.is_terminal else text)
        out.flush()

    def _line(self) -> str:
        k = self._k
        done = min(1.0, k / self.total)
        elapsed = int(time.monotonic() - self._started)
        figures = (f"{100 * done:3.0f}% t = {k * self.dt:.2f} s "
                   f"{elapsed // 3600}:{elapsed // 60 % 60:02d}:{elapsed % 60:02d}")
        # On one line of the terminal, or the redraw would start a new one each time: the bar shrinks
        # first, then the description.
        room = console.width - cell_len(figures) - 3
        description = self.description
        if cell_len(description) > room:
            description = set_cell_size(description, max(0, room - 1)) + "…"
        width = max(0, min(self.WIDTH, room - cell_len(description)))
        filled = round(done * width)
        bar, rest = "━" * filled, "━" * (width - filled)
        if self._color:  # Rich's colours: bold, pink, grey
            description = f"\x1b[1m{description}\x1b[0m"
            bar, rest = f"\x1b[38;5;197m{bar}", f"\x1b[38;5;237m{rest}\x1b[0m"
        else:
            rest = " " * len(rest)
        return f"{description} {bar}{rest} {figures}"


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


def write_json(target: str, data: dict) -> None:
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


def show_comparison(datas, reports, baseline: str | None, json_out: str | None, plot: Path | None) -> None:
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
        write_json(json_out, comp.to_json())
    if plot is not None:
        from hilctl.plots import compare_figures

        runs = list(zip(comp.labels, datas, strict=True))
        write_figures(lambda: compare_figures(runs, plot, reports[0].error_reference, reports[0].transient_s), plot,
                      json_out)


def write_figures(write, plot: Path, json_out: str | None) -> None:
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
