"""Calling hilctl's command line in-process (fast enough for fuzzing) or as a program, and the output
contract every call must keep: exit 0; or exit 2 with one line and no traceback; or exit 1 with a fault
line. HILCTL_RAISE_INTERNAL_ERRORS (tests/conftest.py) makes an internal error raise out of invoke().
The one place for the installed program (HILCTL), its environment (ENV) and the helpers that run it."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from conftest import wait_until

HILCTL = Path(sys.executable).with_name("hilctl")
ENV = {**os.environ, "COLUMNS": "250", "NO_COLOR": "1", "TERM": "dumb"}


@dataclass
class Call:
    code: int
    out: str
    err: str

    @property
    def err_lines(self) -> list[str]:
        return [line for line in self.err.splitlines() if line.strip()]


def invoke(*args: str, cwd: Path | None = None, stdout=None) -> Call:
    """`hilctl ARGS` in this process: hilctl.cli.main() with argv, cwd, stdout and stderr swapped, and
    everything main() changes (signal handlers, logging) put back afterwards."""
    from hilctl import cli, cli_app

    saved_signals = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    root = logging.getLogger()
    saved_handlers, saved_level = root.handlers[:], root.level
    saved_argv, saved_cwd = sys.argv, os.getcwd()
    saved_widths = cli_app.console._width, cli_app.err_console._width
    cli_app.console._width = cli_app.err_console._width = 250  # as the programs get COLUMNS=250
    out, err = io.StringIO(), io.StringIO()
    code = None
    try:
        if cwd is not None:
            os.chdir(cwd)
        sys.argv = ["hilctl", *args]
        with contextlib.redirect_stdout(stdout if stdout is not None else out), contextlib.redirect_stderr(err):
            try:
                cli.main()
            except SystemExit as exc:
                code = exc.code
    finally:
        sys.argv = saved_argv
        os.chdir(saved_cwd)
        cli_app.console._width, cli_app.err_console._width = saved_widths
        for s, handler in saved_signals.items():
            signal.signal(s, handler)
        root.handlers[:] = saved_handlers
        root.setLevel(saved_level)
        logging.captureWarnings(False)
    return Call(code if isinstance(code, int) else 0, out.getvalue(), err.getvalue())


def hilctl(*args, cwd: Path, timeout: float = 120, env: dict | None = None, **kwargs) -> Call:
    """`hilctl ARGS` as a program (arguments may be paths), to its end; kwargs go to subprocess.run."""
    proc = subprocess.run([str(HILCTL), *map(str, args)], cwd=cwd, env={**ENV, **(env or {})}, capture_output=True,
                          text=True, timeout=timeout, **kwargs)
    return Call(proc.returncode, proc.stdout, proc.stderr)


def start(*args, cwd: Path, env: dict | None = None, **kwargs) -> subprocess.Popen:
    """`hilctl ARGS` started as a program, its output piped (as text) unless kwargs for Popen say otherwise."""
    kwargs = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **kwargs}
    return subprocess.Popen([str(HILCTL), *map(str, args)], cwd=cwd, env={**ENV, **(env or {})}, **kwargs)


def ok(call: Call) -> Call:
    """The call, which exited 0 without a traceback."""
    assert call.code == 0, f"exit {call.code}\nstdout:\n{call.out}\nstderr:\n{call.err}"
    assert "Traceback" not in call.err, call.err
    return call


def logs_in(folder: Path) -> list[Path]:
    """The logs in folder (none if it does not exist), sorted."""
    return sorted(folder.glob("*.mcap"))


def wait_for_log(proc: subprocess.Popen, folder: Path, min_bytes: int = 1, timeout: float = 300) -> Path:
    """The log of the run `proc` once it holds min_bytes on disk, the run still going: the readiness signal.
    A log's header is a few kB; past 20 kB it holds its first chunk of cycles, so the loop runs."""

    def the_log() -> Path | None:
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"the run ended early, exit {proc.returncode}\n{out}\n{err}")
        paths = logs_in(folder)
        return paths[0] if paths and paths[0].stat().st_size >= min_bytes else None

    try:
        return wait_until(the_log, timeout, what=f"a log of {min_bytes} bytes in {folder}")
    except AssertionError:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        raise


def interpreter_start_s() -> float:
    """How long this machine takes to start a Python interpreter that does nothing: the delays of the tests
    that interrupt a program at a moment of its start count from it, so that a slow machine shifts them."""
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    return time.perf_counter() - started


def check_contract(call: Call, what: str = "") -> None:
    """The promise of every command: no traceback, no internal error; exit 0, or exit 2 with one
    'hilctl: error:' line, or exit 1 with one fault line."""
    where = f"{what}\nexit {call.code}\nstderr:\n{call.err}"
    assert "Traceback" not in call.err + call.out, where
    assert "internal error" not in call.err, where
    assert "Exception ignored" not in call.err, where
    errors = [line for line in call.err_lines if not line.startswith("hilctl: warning: ")]
    if call.code == 0:
        assert not [line for line in errors if line.startswith("hilctl: error")], where
    elif call.code == 2:
        assert len(errors) == 1 and errors[0].startswith("hilctl: error: "), where
    elif call.code == 1:
        assert len(errors) == 1 and errors[0].startswith(("run stopped: ", "hilctl: error: ")), where
    else:
        raise AssertionError(f"unexpected exit code: {where}")


def sole_error_line(call: Call, *parts: str) -> str:
    """Stricter than one_error_line: stderr is one line and nothing else (not even a warning), an error
    naming each of parts, and no traceback in either stream. The line."""
    assert "Traceback" not in call.err + call.out, call.err
    lines = call.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("hilctl: error: "), f"exit {call.code}\nstderr:\n{call.err}"
    for part in parts:
        assert part in lines[0], (part, lines[0])
    return lines[0]


def one_error_line(call: Call, *parts: str) -> str:
    check_contract(call)
    assert call.code == 2, call
    line = call.err_lines[-1]
    for part in parts:
        assert part in line, (part, line)
    return line
