"""Running per-joint statistics of a run, kept in O(1) memory on the control thread."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class JointSummary:
    rms_e: np.ndarray
    max_e: np.ndarray
    mean_e_after: np.ndarray  # mean |e| after the transient (NaN if the run ended before it)
    rms_tau: np.ndarray
    peak_tau: np.ndarray


class RunStats:
    def __init__(self, n: int, transient_s: float):
        self.transient_s = transient_s
        self.count = 0
        self.count_after = 0
        self.sum_e2 = np.zeros(n)
        self.max_e = np.zeros(n)
        self.sum_abs_e_after = np.zeros(n)
        self.sum_tau2 = np.zeros(n)
        self.peak_tau = np.zeros(n)
        self._abs = np.zeros(n)

    def add(self, t: float, e: np.ndarray, tau: np.ndarray) -> None:
        self.count += 1
        self.sum_e2 += e * e
        np.abs(e, out=self._abs)
        np.maximum(self.max_e, self._abs, out=self.max_e)
        if t >= self.transient_s:
            self.count_after += 1
            self.sum_abs_e_after += self._abs
        self.sum_tau2 += tau * tau
        np.maximum(self.peak_tau, np.abs(tau), out=self.peak_tau)

    def summary(self) -> JointSummary:
        n = max(self.count, 1)
        after = self.sum_abs_e_after / self.count_after if self.count_after else np.full_like(self.max_e, np.nan)
        return JointSummary(
            rms_e=np.sqrt(self.sum_e2 / n),
            max_e=self.max_e.copy(),
            mean_e_after=after,
            rms_tau=np.sqrt(self.sum_tau2 / n),
            peak_tau=self.peak_tau.copy(),
        )
