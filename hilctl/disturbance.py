"""External disturbance torques τ_d(t) (N·m) applied to the simulated arm."""

from __future__ import annotations

import numpy as np

# d_i = A_i·sin(ω_i t) + B_i·e^(−10t), one vector expression instead of six scalar ones.
_PAPER_A = np.array([1.0, 0.4, 1.0, 0.2, 1.0, 0.4])
_PAPER_W = np.array([1.0, np.pi, 1.0, 2 * np.pi, 1.0, 2 * np.pi])
_PAPER_B = np.array([1.0, 0.0, 1.0, 0.0, 1.0, 0.0])
_PAPER_DECAY = 10.0


def paper(t: float) -> np.ndarray:
    """The six-joint disturbance of the paper's section 5 (N·m):
    [sin t + e^(−10t), 0.4 sin πt, sin t + e^(−10t), 0.2 sin 2πt, sin t + e^(−10t), 0.4 sin 2πt]."""
    return _PAPER_A * np.sin(_PAPER_W * t) + _PAPER_B * np.exp(-_PAPER_DECAY * t)


class Disturbance:
    """`kind` 'paper' (needs six joints), 'constant' (`values`) or 'none', times `scale`.

    Every kind is d(t) = scale·(A·sin(ω t + φ) + B·e^(−λ t) + C) per joint; `terms` gives (A, ω, B, C, φ)
    and λ, which the simulated arm's compiled integrator evaluates itself. φ (`phase`, rad) is 0 unless
    the model is drawn (plant.uncertainty.disturbance_phase)."""

    KINDS = ("none", "paper", "constant")

    def __init__(self, kind: str, n: int, scale: float = 1.0, values: np.ndarray | None = None,
                 phase: np.ndarray | float = 0.0):
        if kind not in self.KINDS:
            raise ValueError(f"unknown disturbance kind {kind!r}")
        if kind == "paper" and n != 6:
            raise ValueError(f"the paper's disturbance is defined for 6 joints, the robot has {n}")
        self.kind = kind
        self.scale = float(scale)
        self.terms = np.zeros((5, n))
        self.terms[4] = phase
        self.decay = 0.0
        if kind == "paper":
            self.terms[0], self.terms[1], self.terms[2] = _PAPER_A, _PAPER_W, _PAPER_B
            self.decay = _PAPER_DECAY
        elif kind == "constant":
            self.terms[3] = 0.0 if values is None else np.asarray(values, dtype=float)

    def __call__(self, t: float) -> np.ndarray:
        a, w, b, c, phase = self.terms
        return self.scale * (a * np.sin(w * t + phase) + b * np.exp(-self.decay * t) + c)
