"""Calling hilctl's command line in-process (fast enough for fuzzing) or as a program, and the output
contract every call must keep: exit 0; or exit 2 with one line and no traceback; or exit 1 with a fault
line. HILCTL_RAISE_INTERNAL_ERRORS (tests/conftest.py) makes an internal error raise out of invoke()."""

from __future__ import annotations

import contextlib
import io
import logging
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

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


def hilctl(*args: str, cwd: Path, timeout: float = 120, env: dict | None = None, **kwargs) -> Call:
    proc = subprocess.run([str(HILCTL), *args], cwd=cwd, env={**ENV, **(env or {})}, capture_output=True, text=True,
                          timeout=timeout, **kwargs)
    return Call(proc.returncode, proc.stdout, proc.stderr)


def start(*args: str, cwd: Path, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([str(HILCTL), *args], cwd=cwd, env={**ENV, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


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


def one_error_line(call: Call, *parts: str) -> str:
    check_contract(call)
    assert call.code == 2, call
    line = call.err_lines[-1]
    for part in parts:
        assert part in line, (part, line)
    return line
