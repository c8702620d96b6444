"""Suite-wide settings and hooks."""

from __future__ import annotations

import os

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
