"""Plants: the simulated arm (sim.py) and the arm on a CAN bus (can.py); here, the kinds a profile may name.

PLANT_KINDS is the one place that says what a run does differently for each kind (plant.kind): the
profile's schema takes its names from it, and hilctl.experiment asks an entry what to do, never which kind
it is. Kept free of the plants' own imports, and of the builders': hilctl.profile imports it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from hilctl.errors import ProfileError
from hilctl.log_format import FRAMES_TOPIC, TIMING_TOPIC

if TYPE_CHECKING:
    from hilctl.profile import LoadedProfile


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
    # The plant is built from the profile at the run's period (hilctl.builders.make_plant); False: it
    # comes with the bus (Experiment.connect()).
    from_profile: bool


PLANT_KINDS: dict[str, PlantKind] = {kind.name: kind for kind in (
    PlantKind("sim", on_bus=False, paced=False, log_topics=(), lossless_log=True, from_profile=True),
    PlantKind("can", on_bus=True, paced=True, log_topics=(TIMING_TOPIC, FRAMES_TOPIC), lossless_log=False,
              from_profile=False),
)}


def plant_kind(lp: LoadedProfile) -> PlantKind:
    name = lp.profile.plant.kind
    kind = PLANT_KINDS.get(name)
    if kind is None:  # an error, never a fallback: a run must never take an arm for a simulation, or the reverse
        raise ProfileError(f"{lp.where('plant.kind')}: unknown plant kind {name!r}; expected one of "
                           f"{', '.join(PLANT_KINDS)}")
    return kind
