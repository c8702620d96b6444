"""The `hilctl` program: main() runs the command line (hilctl.cli_app's Typer app, the commands registered
by the modules imported at the end), and turns errors into one line and an exit code. The commands are thin:
parse, load the profile, call one library function, render.

Heavy modules (numpy, Pinocchio, mcap) are imported inside the commands so `hilctl --help` is quick.
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_while_starting(signum, frame) -> None:
    """Ctrl-C before main() runs (the imports take a few tenths of a second): nothing is open yet."""
    os.write(2, b"hilctl: interrupted\n")
    os._exit(130)


# The program (`hilctl`, `python -m hilctl`), not a library import: any other `python -m` program's
# argv[0] is its own __main__.py, and `python -m pytest` would lose Ctrl-C to this handler.
if os.path.basename(sys.argv[0]) == "hilctl" or sys.argv[0].endswith(os.path.join("hilctl", "__main__.py")):
    signal.signal(signal.SIGINT, _interrupted_while_starting)

import logging  # noqa: E402
from pathlib import Path  # noqa: E402

from hilctl.cli_app import app, err_console, interrupt_state, say_interrupted  # noqa: E402
from hilctl.errors import HilctlError  # noqa: E402
from hilctl.text import plain  # noqa: E402

INTERNAL_ERRORS_RAISE = "HILCTL_RAISE_INTERNAL_ERRORS"  # set by the test suite: an internal error fails it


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
    interrupt_state["seen"] = "SIGINT"
    raise KeyboardInterrupt("SIGINT")


def _unraisable(args) -> None:
    """A Ctrl-C whose handler ran inside a callback Python cannot raise from (a weakref's callback during
    an import, a __del__) is not printed as "Exception ignored": _on_sigint has noted it, and the command's
    next checkpoint (hilctl.cli_app.checkpoint) raises it where it can stop the command."""
    if args.exc_type is not None and issubclass(args.exc_type, KeyboardInterrupt):
        return
    sys.__unraisablehook__(args)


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


def _bare_live_default(args: list[str]) -> list[str]:
    """`--live` with no address (last, or before another option) means the default one: Click has no
    option whose value may be left out."""
    if "--live" not in args:
        return args
    from hilctl.live import DEFAULT_ADDRESS

    return [f"--live={DEFAULT_ADDRESS}" if a == "--live" and (i + 1 == len(args) or args[i + 1].startswith("-"))
            else a for i, a in enumerate(args)]


def main() -> None:
    _log_to_stderr()
    logging.captureWarnings(True)  # a library's warning is one line through the formatter, not raw
    stdout = _guard_output()
    signal.signal(signal.SIGINT, _on_sigint)
    previous_unraisable, sys.unraisablehook = sys.unraisablehook, _unraisable
    interrupt_state["seen"], interrupt_state["said"] = None, False
    code = 0
    sys.argv[1:] = _bare_live_default(sys.argv[1:])
    try:
        app()  # Click's standalone mode: usage errors, typer.Exit and Abort end in SystemExit
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if code == 130:
            say_interrupted()  # Typer turns a Ctrl-C while it parses into a silent exit 130
    except HilctlError as exc:
        err_console.print(f"hilctl: error: {plain(exc)}", markup=False, highlight=False, soft_wrap=True)
        code = exc.exit_code
    except KeyboardInterrupt:
        # A run in progress catches Ctrl-C itself and closes its log; this is Ctrl-C anywhere else.
        say_interrupted()
        code = 130
    except Exception as exc:
        code = _internal_error(exc)
    # From here on a Ctrl-C is noted, not raised: an exception in the last flushes, or in the interpreter's
    # shutdown, would be a traceback and an exit by the signal (-2) after work that is done.
    signal.signal(signal.SIGINT, lambda signum, frame: interrupt_state.update(seen="SIGINT"))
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
    if interrupt_state["seen"] is not None and code in (0, 130):
        say_interrupted()
        code = 130
    sys.unraisablehook = previous_unraisable  # main() runs in-process too (tests)
    sys.exit(code)


# The command modules register their commands on the app, in the order `hilctl --help` lists them.
# isort: off
from hilctl import cli_run  # noqa: E402,F401 - run, emulate, profiles
from hilctl import cli_identify  # noqa: E402,F401 - identify
from hilctl import cli_analysis  # noqa: E402,F401 - report, compare, replay, sweep
from hilctl import bringup_cli  # noqa: E402,F401 - motors, monitor, zero
# isort: on
