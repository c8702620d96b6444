"""Metrics of a run log and comparisons between runs (the paper's Table 2).

Vectorised over whole logs; no printing (the CLI renders). Errors are taken against the true position
where the log has it, otherwise against the measured one, and every result says which.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from hilctl.errors import HilctlError
from hilctl.log_reader import LogData

# Per-joint metrics, in the order they are shown; all "lower is better" (improvements are reductions).
METRICS: dict[str, str] = {
    "rms_e": "RMS |e| over the whole run [rad]",
    "mean_abs_e": "mean |e| over the whole run [rad]",
    "rms_e_after": "RMS |e| after the transient [rad]",
    "mean_abs_e_after": "mean |e| after the transient [rad]",
    "max_abs_e": "max |e| [rad]",
    "settling_time_5pct": "settling time into ±5 % of the joint's peak |e| [s]",
    "settling_time_band": "settling time into the fixed band ±band_rad [s]",
    "rms_tau": "RMS of the applied torque [N·m]",
    "peak_tau": "peak |applied torque| [N·m]",
    "tau_variation_per_s": "total variation of the applied torque per second (chattering) [N·m/s]",
    "time_at_limit_s": "time the applied torque sat at its limit [s]",
}
OBSERVER_METRICS: dict[str, str] = {
    "rms_q_error": "RMS of q̂ − q_true [rad]",
    "rms_qd_error": "RMS of q̂̇ − q̇_true [rad/s]",
    "rms_d_error": "RMS of d̂ − d_true [N·m]",
    "rms_d_error_after": "RMS of d̂ − d_true after the transient [N·m]",
}


def rms(x: np.ndarray, axis: int = 0) -> np.ndarray:
    return np.sqrt(np.mean(np.square(x), axis=axis)) if len(x) else np.full(x.shape[1:], np.nan)


def mean_abs(x: np.ndarray, axis: int = 0) -> np.ndarray:
    return np.mean(np.abs(x), axis=axis) if len(x) else np.full(x.shape[1:], np.nan)


def settling_time(t: np.ndarray, abs_e: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """Per column: the first time after which |e| stays within the threshold (t[0] if it always was,
    NaN if it is outside at the last sample: it never settled)."""
    outside = abs_e > threshold
    n = len(t)
    # Index of the last sample outside the band, per column (-1 when none).
    last = np.where(outside.any(axis=0), n - 1 - np.argmax(outside[::-1], axis=0), -1)
    result = np.full(abs_e.shape[1], np.nan)
    settled = last < n - 1
    result[settled] = t[last[settled] + 1]
    return result


def total_variation_per_s(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    span = t[-1] - t[0] if len(t) > 1 else 0.0
    if span <= 0:
        return np.full(x.shape[1], np.nan)
    return np.sum(np.abs(np.diff(x, axis=0)), axis=0) / span


def time_at_limit(t: np.ndarray, tau: np.ndarray, limit: np.ndarray | None, dt: float) -> np.ndarray:
    if limit is None:
        return np.full(tau.shape[1], np.nan)
    at = np.abs(tau) >= limit * (1.0 - 1e-9)
    return np.count_nonzero(at, axis=0) * dt


def _json_arrays(values: dict[str, np.ndarray]) -> dict[str, list[float | None]]:
    """JSON has no NaN: a metric that does not exist (never settled, no limit) is null."""
    return {k: [float(x) if np.isfinite(x) else None for x in v] for k, v in values.items()}


def improvement_pct(baseline: np.ndarray, value: np.ndarray) -> np.ndarray:
    """(baseline − value) / baseline · 100: positive when the run is better (lower) than the baseline."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(baseline != 0, (baseline - value) / baseline * 100.0, np.nan)


@dataclass
class RunReport:
    """Everything `hilctl report` shows about one log."""

    path: str
    complete: bool
    cycles: int
    config: dict[str, str]
    joint_names: list[str]
    error_reference: str  # "q_true" or "q_meas"
    transient_s: float
    band_rad: float
    metrics: dict[str, np.ndarray]
    observer: dict[str, np.ndarray] | None
    events: list[dict] = field(default_factory=list)
    timing: dict[str, float] | None = None  # real-time runs: lateness (s) and missed periods
    observer_reference: str | None = None  # "truth", or "d_residual" (a replayed hardware log), or None

    @property
    def faults(self) -> list[dict]:
        return [e for e in self.events if e.get("kind") == "fault"]

    @property
    def label(self) -> str:
        return self.config.get("controller") or self.path

    def to_json(self) -> dict:
        arr = _json_arrays
        return {
            "log": self.path,
            "complete": self.complete,
            "cycles": self.cycles,
            "config": self.config,
            "joints": self.joint_names,
            "error_reference": self.error_reference,
            "transient_s": self.transient_s,
            "band_rad": self.band_rad,
            "metrics": arr(self.metrics),
            "observer": None if self.observer is None else arr(self.observer),
            "observer_reference": self.observer_reference,
            "timing": self.timing,
            "events": self.events,
            "faults": self.faults,
        }


def _config(meta: dict[str, str], t: np.ndarray) -> dict[str, str]:
    keys = ("profile_name", "controller", "observer", "seed", "duration_s", "rate_hz", "plant",
            "hilctl_version", "pinocchio_version", "replay_of", "open_loop")
    config = {k: meta[k] for k in keys if k in meta}
    if "plant" not in config:  # a log from before the key: the profile says (parsed only then: a sweep's
        profile = {}           # point would spend more on it than on a second of its cycles)
        try:
            profile = yaml.safe_load(meta.get("profile", "")) or {}
        except yaml.YAMLError:
            pass
        if isinstance(profile, dict):
            config["plant"] = str((profile.get("plant") or {}).get("kind", "unknown"))
    if len(t) > 1 and "rate_hz" not in config:
        config["rate_hz"] = f"{1.0 / np.median(np.diff(t)):.6g}"
    return config


def _floats(text: str | None, n: int) -> np.ndarray | None:
    try:
        values = np.array([float(x) for x in text.split(",")])
    except (AttributeError, ValueError):
        return None
    return values if values.size == n else None


def analyse(log: LogData, transient_s: float | None = None, band_rad: float = 1e-3) -> RunReport:
    """The metrics of one run. transient_s defaults to the run's own (its profile's transient_s)."""
    meta = log.metadata
    f, t = log.fields, log.t
    n = f["q_des"].shape[1]
    truth = log.has_truth()
    ref = "q_true" if truth else "q_meas"
    if transient_s is None:
        transient_s = float(meta.get("transient_s", 2.0))
    e = f["q_des"] - f[ref]
    abs_e = np.abs(e)
    after = t >= transient_s
    tau = f["tau_applied"]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    peak = abs_e.max(axis=0) if len(t) else np.full(n, np.nan)
    metrics = {
        "rms_e": rms(e),
        "mean_abs_e": mean_abs(e),
        "rms_e_after": rms(e[after]),
        "mean_abs_e_after": mean_abs(e[after]),
        "max_abs_e": peak,
        "settling_time_5pct": settling_time(t, abs_e, 0.05 * peak) if len(t) else np.full(n, np.nan),
        "settling_time_band": settling_time(t, abs_e, np.full(n, band_rad)) if len(t) else np.full(n, np.nan),
        "rms_tau": rms(tau),
        "peak_tau": np.abs(tau).max(axis=0) if len(t) else np.full(n, np.nan),
        "tau_variation_per_s": total_variation_per_s(t, tau),
        "time_at_limit_s": time_at_limit(t, tau, _floats(meta.get("torque_limit"), n), dt),
    }
    observer, observer_reference = None, None
    if truth:
        d_err = f["d_hat"] - f["d_true"]
        observer_reference = "truth"
        observer = {
            "rms_q_error": rms(f["q_hat"] - f["q_true"]),
            "rms_qd_error": rms(f["qd_hat"] - f["qd_true"]),
            "rms_d_error": rms(d_err),
            "rms_d_error_after": rms(d_err[after]),
        }
    elif "d_residual" in f:  # a replayed hardware log: d̂ against the nominal model's residual, where it exists
        d_err = f["d_hat"] - f["d_residual"]
        known = np.isfinite(d_err).all(axis=1)
        observer_reference = "d_residual"
        observer = {"rms_q_error": np.full(n, np.nan), "rms_qd_error": np.full(n, np.nan),
                    "rms_d_error": rms(d_err[known]), "rms_d_error_after": rms(d_err[known & after])}
    timing = None
    if log.timing:
        late = log.timing["lateness"]
        timing = {"cycles": int(late.size), "mean": float(np.mean(late)), "std": float(np.std(late)),
                  "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)),
                  "max": float(np.max(late)), "missed": int(np.nansum(log.timing["missed"])),
                  "compute_p50": float(np.percentile(log.timing["observe"] + log.timing["control"]
                                                     + log.timing["shape"], 50))}
    names = meta.get("joint_names", "")
    joint_names = names.split(",") if names and len(names.split(",")) == n else [f"joint {i + 1}" for i in range(n)]
    return RunReport(
        path=str(log.path),
        complete=log.complete,
        cycles=len(t),
        config=_config(meta, t),
        joint_names=joint_names,
        error_reference=ref,
        transient_s=transient_s,
        band_rad=band_rad,
        metrics=metrics,
        observer=observer,
        observer_reference=observer_reference,
        events=list(log.events),
        timing=timing,
    )


@dataclass
class Comparison:
    labels: list[str]
    baseline: str
    runs: list[RunReport]
    improvement: dict[str, dict[str, np.ndarray]]  # label -> metric -> per-joint %, runs other than the baseline

    def to_json(self) -> dict:
        return {
            "baseline": self.baseline,
            "runs": [{"label": label, **r.to_json()} for label, r in zip(self.labels, self.runs, strict=False)],
            "improvement_pct": {label: _json_arrays(values) for label, values in self.improvement.items()},
        }


def unique_labels(reports: list[RunReport]) -> list[str]:
    """Controller names; where two runs share one, with the log's file name, then with a number."""
    labels = [r.label for r in reports]
    labels = [lab if labels.count(lab) == 1 else f"{lab} ({Path(r.path).name})"
              for lab, r in zip(labels, reports, strict=True)]
    return [lab if labels.count(lab) == 1 else f"{lab} #{i + 1}" for i, lab in enumerate(labels)]


def compare(reports: list[RunReport], baseline: int = 0) -> Comparison:
    joints = {len(r.joint_names) for r in reports}
    if len(joints) > 1:
        raise HilctlError(f"cannot compare runs with different joint counts ({sorted(joints)})")
    labels = unique_labels(reports)
    base = reports[baseline]
    improvement = {
        label: {m: improvement_pct(base.metrics[m], r.metrics[m]) for m in METRICS}
        for label, r in zip(labels, reports, strict=False) if r is not base
    }
    return Comparison(labels=labels, baseline=labels[baseline], runs=reports, improvement=improvement)
