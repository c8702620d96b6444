"""The names a profile and the command line accept: the strategies (controllers), the observers and the
sweep backends. Each list is kept once, here, and the profile's schema, `--help`, shell completion and
the errors all read it.

Names and dotted paths only: the maths (NumPy, Pinocchio, Numba) takes a second or more to import,
which `hilctl --help` and every TAB of the shell completion would otherwise wait for.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Strategy:
    """A controller a profile may name. `build` is "module:function", imported when a run builds the
    controller: function(name, lp, robot) → hilctl.controllers.Controller."""

    build: str
    observer: str  # the observer `observer.kind: auto` gives it
    description: str

    def builder(self):
        module, _, function = self.build.partition(":")
        return getattr(importlib.import_module(module), function)


# Every strategy a profile's `controllers` and `--controller` may name; hilctl.builders.make_controller
# builds one from here and refuses any other name.
CONTROLLERS: dict[str, Strategy] = {
    "nftsmc": Strategy("hilctl.builders:classic_nftsmc", "none",
                       "NFTSMC, classic reaching law, measured q, finite-difference q̇"),
    "e-nftsmc": Strategy("hilctl.builders:improved_nftsmc", "eso", "E-NFTSMC, improved reaching law with Han's ESO"),
    "e-e-nftsmc": Strategy("hilctl.builders:improved_nftsmc", "ekf-eso",
                           "E-E-NFTSMC, improved reaching law with the EKF-ESO (the paper's)"),
    "ctc-pd": Strategy("hilctl.builders:computed_torque_pd", "none", "computed-torque PD baseline"),
}

# Every observer a profile's `observer.kind` may name besides "auto" (the strategy's own). Each is built
# by hilctl.builders.OBSERVERS, which imports the maths; tests/test_profile.py holds the two to the same names.
OBSERVER_KINDS: tuple[str, ...] = ("none", "eso", "ekf-eso", "kf-eso")

# `hilctl sweep --backend`: where the points run (hilctl.sweep.run_sweep).
SWEEP_BACKENDS: dict[str, str] = {
    "local": "worker processes",
    "dask": "Dask distributed: a local cluster, or the scheduler at --address",
}

# `hilctl report SWEEP --joint`: one number per point from the metric's joints, besides a joint's own number
# or name (the sweep's robot has them: no list can say them beforehand).
JOINT_AGGREGATES: tuple[str, ...] = ("mean", "max")


def listed(names) -> str:
    """a, b or c."""
    names = list(names)
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"
