"""Compilation of the per-cycle kernels with Numba.

A control cycle is a few dozen operations on 6-vectors and one 18×18 covariance. Done as NumPy calls,
each costs about a microsecond of dispatch for nanoseconds of arithmetic; compiled, a whole step
costs about what one NumPy call did. Kernels are plain functions of arrays and floats, written as
loops, and every one has a NumPy form in the tests that it must match.

cache=True keeps the machine code next to the module (or in the user's cache when that is read-only),
so only the first run after an install pays for compilation. nogil lets the log writer run on the
other core while a kernel computes. error_model="numpy": a division by zero gives inf/NaN, which the
supervisor catches, rather than an exception thrown from inside the cycle.
"""

from __future__ import annotations

import os
from pathlib import Path

import numba

PACKAGE = Path(__file__).parent


def kernel(fn):
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:  # no writable place for a cache (a read-only install, no HOME): compile every run
        return numba.njit(nogil=True, error_model="numpy")(fn)


def cache_is_cold() -> bool:
    """True when no kernel has been compiled into the cache yet (the first run after an install): the
    package's own, or NUMBA_CACHE_DIR's where that is set; False when it has, or when the package is
    read-only and the cache lives elsewhere."""
    elsewhere = os.environ.get("NUMBA_CACHE_DIR")
    if elsewhere:
        return not any(Path(elsewhere).rglob("*.nbi"))
    if not os.access(PACKAGE, os.W_OK):
        return False
    return not any(PACKAGE.rglob("__pycache__/*.nbi"))
