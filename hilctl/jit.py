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
import sys
import types
from pathlib import Path

import numba

PACKAGE = Path(__file__).parent


def kernel(fn):
    try:
        compiled = numba.njit(cache=True, nogil=True, error_model="numpy")(fn)
    except RuntimeError:  # no writable place for a cache (a read-only install, no HOME): compile every run
        return numba.njit(nogil=True, error_model="numpy")(fn)
    _stamp_with_sources(compiled, sys.modules[fn.__module__])
    return compiled


def _stamp_with_sources(compiled, module) -> None:
    """Numba holds a cached kernel fresh while the file that defines it keeps its mtime and size, and links
    the kernels it calls from other modules into its own machine code: after one of those changed (an edit,
    a checkout), the cached caller would run their old code. The simulated cycles (hilctl.sim_cycles) call
    the supervision's and the shaping's. So a kernel's cache stamp also holds the mtime and size of every
    hilctl module its own reaches. Where Numba's cache has no such stamp (another version's internals),
    it is left as Numba made it."""
    cache_file = getattr(getattr(compiled, "_cache", None), "_cache_file", None)
    if cache_file is not None and hasattr(cache_file, "_source_stamp"):
        cache_file._source_stamp = (cache_file._source_stamp, sources_stamp(module))


def sources_stamp(module) -> tuple[tuple[str, int, int], ...]:
    """(path, mtime_ns, size) of `module` and of every hilctl module it reaches through its globals
    (imported modules, and the modules of compiled functions it imported by name), sorted."""
    seen: dict[str, tuple[str, int, int]] = {}
    todo = [module]
    while todo:
        mod = todo.pop()
        name, path = getattr(mod, "__name__", ""), getattr(mod, "__file__", None)
        if (mod is not module and not name.startswith("hilctl")) or path is None or path in seen:
            continue
        stat = os.stat(path)
        seen[path] = (path, stat.st_mtime_ns, stat.st_size)
        for value in list(vars(mod).values()):
            if isinstance(value, types.ModuleType):
                todo.append(value)
            elif hasattr(value, "py_func"):  # a compiled function imported by name
                todo.append(sys.modules.get(value.py_func.__module__))
    return tuple(sorted(seen.values()))


def cache_is_cold() -> bool:
    """True when no kernel has been compiled into the cache yet (the first run after an install): the
    package's own, or NUMBA_CACHE_DIR's where that is set; False when it has, or when the package is
    read-only and the cache lives elsewhere."""
    return not _in_cache("*.nbi")


def stretches_cached() -> bool:
    """Whether a simulation's compiled stretches (hilctl.sim_cycles.run_cycles) are in the cache; True
    where that cannot be told (as cache_is_cold)."""
    return _in_cache("sim_cycles.run_cycles-*.nbi")


def _in_cache(pattern: str) -> bool:
    elsewhere = os.environ.get("NUMBA_CACHE_DIR")
    if elsewhere:
        return any(Path(elsewhere).rglob(pattern))
    if not os.access(PACKAGE, os.W_OK):
        return True
    return any(PACKAGE.rglob(f"__pycache__/{pattern}"))
