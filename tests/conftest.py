"""Suite-wide settings and hooks."""

from __future__ import annotations

import os
import signal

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
