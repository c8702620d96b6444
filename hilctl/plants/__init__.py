"""Plants: the simulated arm (sim.py) and the arm on a CAN bus (can.py); here, the kinds a profile may name.

PLANT_KINDS is the one place that says what a run does differently for each kind (plant.kind): the
profile's schema takes its names from it, and hilctl.experiment asks an entry what to do, never which kind
it is. Kept free of the plants' own imports: hilctl.profile imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from hilctl.errors import ProfileError
from hilctl.log_format import FRAMES_TOPIC, TIMING_TOPIC

if TYPE_CHECKING:
    from hilctl.model import Robot
    from hilctl.profile import LoadedProfile
    from hilctl.seams import Plant


@dataclass(frozen=True)
class PlantKind:
    name: str
    # Reached over a bus (hilctl.canrun): a driver and a bus-load check from the profile, the bus opened by
    # Experiment.connect() so that a preflight and consent can come before torque, replies counted.
    on_bus: bool
    # The arm keeps its own time: the loop keeps the wall clock's deadlines (or a lockstep arm's stepped
    # time), where a simulation steps as fast as it can unless asked to pace itself.
    paced: bool
    log_topics: tuple[str, ...]  # the log's topics beyond /hil/cycle and /hil/events
    # The log waits for its writer rather than drop: right without a deadline (a simulation can outrun the
    # disk), wrong on hardware.
    lossless_log: bool
    # The plant, from the profile at the run's period; None: it comes with the bus (Experiment.connect()).
    build: Callable[[LoadedProfile, Robot, float], Plant] | None


def _simulated(lp: LoadedProfile, robot: Robot, dt: float) -> Plant:
    from hilctl.builders import make_plant  # not at the top: builders imports the profile, which imports this

    return make_plant(lp, robot, dt)


PLANT_KINDS: dict[str, PlantKind] = {kind.name: kind for kind in (
    PlantKind("sim", on_bus=False, paced=False, log_topics=(), lossless_log=True, build=_simulated),
    PlantKind("can", on_bus=True, paced=True, log_topics=(TIMING_TOPIC, FRAMES_TOPIC), lossless_log=False,
              build=None),
)}


def plant_kind(lp: LoadedProfile) -> PlantKind:
    name = lp.profile.plant.kind
    kind = PLANT_KINDS.get(name)
    if kind is None:  # an error, never a fallback: a run must never take an arm for a simulation, or the reverse
        raise ProfileError(f"{lp.where('plant.kind')}: unknown plant kind {name!r}; expected one of "
                           f"{', '.join(PLANT_KINDS)}")
    return kind
