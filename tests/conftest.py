"""Suite-wide settings."""

import os

# hilctl's top-level guard turns an unexpected exception into one line for users; under the tests it
# lets the exception through (a traceback, a failed assertion on stderr, a failed in-process call), so
# that no internal error passes a test. Subprocesses inherit it.
os.environ.setdefault("HILCTL_RAISE_INTERNAL_ERRORS", "1")
