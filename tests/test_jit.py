"""The kernels' cache: a cached kernel is compiled again once a kernel it calls from another module changed."""

from __future__ import annotations

import os
import subprocess
import sys

from hilctl import jit, sim_cycles

CALLER = """
import hilctl_stale_callee as callee
from hilctl.jit import kernel

@kernel
def twice(x):
    return 2.0 * callee.value(x)

print(twice(1.0))
"""


def _run(folder) -> str:
    env = dict(os.environ, PYTHONPATH=str(folder), NUMBA_CACHE_DIR=str(folder / "cache"))
    done = subprocess.run([sys.executable, str(folder / "hilctl_stale_caller.py")], env=env, capture_output=True,
                          text=True, timeout=300, check=True)
    return done.stdout.strip()


def test_a_cached_kernel_runs_the_new_code_of_a_kernel_it_calls_from_another_module(tmp_path):
    """Numba alone holds the caller's cache fresh by the caller's own file, and would run the callee's old
    code (linked into the caller's) after an edit of the callee's: the simulated cycles would keep an old
    supervision. The callee here changes its source and nothing else."""
    callee = tmp_path / "hilctl_stale_callee.py"
    (tmp_path / "hilctl_stale_caller.py").write_text(CALLER)
    source = "from hilctl.jit import kernel\n\n@kernel\ndef value(x):\n    return x + {}\n"
    callee.write_text(source.format("1.0"))
    assert _run(tmp_path) == "4.0"
    assert _run(tmp_path) == "4.0"  # from the cache
    assert any((tmp_path / "cache").rglob("hilctl_stale_caller.twice-*.nbi"))
    callee.write_text(source.format("10.0"))
    assert _run(tmp_path) == "22.0"


def test_the_compiled_cycles_cache_depends_on_every_module_whose_kernels_they_call():
    files = {os.path.basename(path) for path, _, _ in jit.sources_stamp(sim_cycles)}
    assert {"safety.py", "observers.py", "controllers.py", "rigidbody.py", "rigidbody_derivatives.py", "sim.py",
            "stats.py", "trajectory.py", "sim_cycles.py"} <= files
    assert sim_cycles.run_cycles._cache._cache_file._source_stamp[1] == jit.sources_stamp(sim_cycles)
