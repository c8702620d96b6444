"""hilctl commands forked from the test process, which imported hilctl and loaded its kernels once.

In the VM (tests/vm) a new interpreter spends most of a minute before a command does anything: the
emulated machine reads hundreds of modules over its 9p file system and starts LLVM for the compiled
kernels. A forked command skips that and nothing else: the child runs hilctl's own `main()` with its
argument list, its own environment, and pipes on file descriptors 0-2, as the `hilctl` console script
would. It is a process of its own: signals, exit status and a SIGKILL mid-run behave as for any.

`start(args, env)` returns an object with the part of `subprocess.Popen`'s interface the tests use
(pid, stdout, stderr, poll, wait, communicate, send_signal, kill, returncode), text mode.
"""

from __future__ import annotations

import io
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
import traceback

_warm = False


def warm_up(profiles: tuple[str, ...]) -> None:
    """Import what a run and an emulated arm import and load the kernels they call, once, here: every
    forked command then starts with them loaded."""
    global _warm
    if _warm:
        return
    import numpy as np

    import hilctl.cli  # noqa: F401 - the commands and what they import at start
    from hilctl.builders import load_robot, make_plant
    from hilctl.experiment import Experiment
    from hilctl.profile import load_profile

    for name in profiles:
        lp = load_profile(name)
        for controller in lp.profile.controllers:
            Experiment(lp, controller).close()  # builds the parts and loads their kernels
        robot = load_robot(lp)
        plant = make_plant(lp, robot, 1.0 / lp.profile.emulator.physics_rate_hz)
        plant.exchange(np.zeros(robot.n))  # the emulated arm's physics
    _warm = True


class Forked:
    """One hilctl command in a forked child."""

    def __init__(self, args: list[str], env: dict[str, str]):
        self.args = ["hilctl", *args]
        self.returncode: int | None = None
        self._chunks: dict[int, list[bytes]] = {}
        in_r, in_w = os.pipe()
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child; it never returns
            _child(self.args, env, (in_r, out_w, err_w), (in_w, out_r, err_r))
        self.pid = pid
        for fd in (in_r, out_w, err_w):
            os.close(fd)
        self.stdin = open(in_w, "w", closefd=True)  # noqa: SIM115 - closed by communicate()
        self.stdout = io.TextIOWrapper(open(out_r, "rb"), encoding="utf-8", errors="replace")
        self.stderr = io.TextIOWrapper(open(err_r, "rb"), encoding="utf-8", errors="replace")

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.01)
        return self.returncode

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        """Everything left on stdout and stderr until both close, then the exit status (as Popen's)."""
        if not self.stdin.closed:
            self.stdin.close()
        deadline = None if timeout is None else time.monotonic() + timeout
        chunks = self._chunks  # kept across a call that timed out, as Popen keeps them
        with selectors.DefaultSelector() as sel:
            for stream in (self.stdout, self.stderr):
                if not stream.closed:
                    sel.register(stream.fileno(), selectors.EVENT_READ)
                    chunks.setdefault(stream.fileno(), [])
            while sel.get_map():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                for key, _ in sel.select(left):
                    data = os.read(key.fd, 65536)
                    if data:
                        chunks[key.fd].append(data)
                    else:
                        sel.unregister(key.fd)
        # As Popen's: the pipes are read past the streams' buffers (what a reader buffered stays there).
        texts = [b"".join(chunks.get(s.fileno(), [])).decode("utf-8", "replace") if not s.closed else ""
                 for s in (self.stdout, self.stderr)]
        self.stdout.close()
        self.stderr.close()
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        self.wait(left)
        return texts[0], texts[1]

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _child(argv: list[str], env: dict[str, str], ours: tuple[int, int, int], theirs: tuple[int, int, int]) -> None:
    code = 1
    try:
        for fd in theirs:
            os.close(fd)
        for target, fd in zip((0, 1, 2), ours, strict=True):
            os.dup2(fd, target)
            os.close(fd)
        os.environ.clear()
        os.environ.update(env)
        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGPIPE, signal.SIGQUIT):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        # As PYTHONUNBUFFERED does: every write reaches the pipe at once (a test waits for lines).
        sys.stdin = sys.__stdin__ = io.TextIOWrapper(io.FileIO(0, "r", closefd=False), encoding="utf-8")
        sys.stdout = sys.__stdout__ = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), encoding="utf-8",
                                                       write_through=True)
        sys.stderr = sys.__stderr__ = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), encoding="utf-8",
                                                       write_through=True)
        sys.argv = argv
        _fresh_consoles()
        from hilctl.cli import main

        main()
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - as an interpreter would: the traceback, status 1
        traceback.print_exc()
    finally:
        try:
            for thread in threading.enumerate():  # as the interpreter's exit: non-daemon threads first
                if thread is not threading.current_thread() and not thread.daemon:
                    thread.join()
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _fresh_consoles() -> None:
    """hilctl's consoles read the environment (width, colour, terminal) when made, in the parent: made
    again here, in place, so that every module holding them sees the child's."""
    from hilctl import cli_app

    for console, stderr in ((cli_app.console, False), (cli_app.err_console, True)):
        console.__init__(stderr=stderr, emoji=False)
