"""Running per-joint statistics of a run, kept in O(1) memory on the control thread."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hilctl.jit import kernel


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

    def add(self, t: float, e: np.ndarray, tau: np.ndarray) -> None:
        self.count += 1
        after = t >= self.transient_s
        self.count_after += after
        accumulate(e, tau, after, self.sum_e2, self.max_e, self.sum_abs_e_after, self.sum_tau2, self.peak_tau)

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


@kernel
def accumulate(e, tau, after, sum_e2, max_e, sum_abs_e_after, sum_tau2, peak_tau):
    for j in range(e.size):
        sum_e2[j] += e[j] * e[j]
        max_e[j] = max(max_e[j], abs(e[j]))
        if after:
            sum_abs_e_after[j] += abs(e[j])
        sum_tau2[j] += tau[j] * tau[j]
        peak_tau[j] = max(peak_tau[j], abs(tau[j]))
