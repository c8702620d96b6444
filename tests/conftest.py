"""Suite-wide settings and hooks."""

from __future__ import annotations

import os
import signal
import time

import pytest

# hilctl's top-level guard turns an unexpected exception into one line for users; under the tests it
# lets the exception through (a traceback, a failed assertion on stderr, a failed in-process call), so
# that no internal error passes a test. Subprocesses inherit it.
os.environ.setdefault("HILCTL_RAISE_INTERNAL_ERRORS", "1")


def pytest_report_header(config) -> str | None:
    """The vcan suite's rates follow the machine it runs on (tests/test_vcan.py): say which."""
    if "vcan" not in (config.getoption("markexpr") or ""):
        return None
    from test_vcan import GUEST_CYCLE_S, RATE_HZ

    return f"vcan: a reference cycle takes {GUEST_CYCLE_S * 1e3:.2f} ms here, so the runs loop at {RATE_HZ:g} Hz"


def wait_until(predicate, timeout: float = 60, interval: float = 0.02, what: str = ""):
    """What `predicate()` returns once it is true, asked every `interval` s: the tests wait on a condition
    (a log on disk, rows in a table, a process gone), never a fixed sleep. `timeout` is a generous deadline
    against a hang, not a bound on speed: past it, an AssertionError names what did not happen. A predicate
    may raise to give up at once (the program it waits on ended)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"not within {timeout:g} s: {what or getattr(predicate, '__name__', predicate)}")
        time.sleep(interval)


@pytest.fixture(autouse=True)
def _signal_handlers_are_put_back():
    """A test that leaves a signal handler changed breaks a later one in the same process (a Ctrl-C that
    no longer raises KeyboardInterrupt): each test must leave SIGINT, SIGTERM and SIGHUP as it found them."""
    held = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    before = {s: signal.getsignal(s) for s in held}
    yield
    changed = {signal.Signals(s).name: h for s, h in ((s, signal.getsignal(s)) for s in held) if h != before[s]}
    for s in held:
        signal.signal(s, before[s])
    assert not changed, f"the test left signal handlers changed: {changed}"
