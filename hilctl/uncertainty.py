"""Monte Carlo over the model: the plant.uncertainty keys given as distributions are drawn per seed.

Each key draws from a stream of its own, seeded by the run's seed and the key's name: the same seed gives
the same arm whatever else the profile draws, and the measurement noise (seeded by the seed alone) is
the same arm or not. So a sweep over seeds gives every strategy the same draws, and a point's draws
follow from its profile alone (a resumed sweep, `hilctl run -p points/ID.yaml`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from hilctl.profile import Draw, Uncertainty

PREFIX = "plant.uncertainty."
KEYS = ("mass_scale", "inertia_scale", "viscous_scale", "coulomb_scale", "armature_scale", "disturbance_phase")


@dataclass(frozen=True)
class Drawn:
    """Every uncertainty key as a per-joint (per-link) vector, and the values that were drawn."""

    vectors: dict[str, np.ndarray]  # key -> (n,)
    values: dict[str, float]  # only the drawn ones, by dotted key (+ ".jN" per link, N from 1)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.vectors[key]


def stream(seed: int, key: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(key.encode())])


def draw_one(law: Draw, rng: np.random.Generator, size: int) -> np.ndarray:
    if law.uniform is not None:
        return rng.uniform(law.uniform[0], law.uniform[1], size)
    return rng.normal(law.normal[0], law.normal[1], size)


def draw(uncertainty: Uncertainty, seed: int, n: int) -> Drawn:
    vectors, values = {}, {}
    for key in KEYS:
        law = getattr(uncertainty, key)
        if not isinstance(law, Draw):
            vectors[key] = np.full(n, float(law))
            continue
        x = draw_one(law, stream(seed, key), n if law.per_link else 1)
        if law.per_link:
            values |= {f"{PREFIX}{key}.j{j + 1}": float(v) for j, v in enumerate(x)}
        else:
            values[PREFIX + key] = float(x[0])
        vectors[key] = np.broadcast_to(x, n).copy()
    return Drawn(vectors, values)


def drawn_names(uncertainty: Uncertainty, n: int) -> list[str]:
    """The names of the values `draw` gives, without drawing."""
    names = []
    for key in KEYS:
        law = getattr(uncertainty, key)
        if isinstance(law, Draw):
            names += [f"{PREFIX}{key}.j{j + 1}" for j in range(n)] if law.per_link else [PREFIX + key]
    return names
