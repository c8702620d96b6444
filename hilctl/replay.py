"""Counterfactual replay: a recorded run's measurements and applied torques through an observer again,
and a controller open loop, without a plant or a clock ("same data, different estimator").

Each cycle the loop (hilctl.loop) fed its observer the measured q of the cycle and the torque the
measured state evolved under: in simulation the command just held (tau_applied one logged cycle
before), on a bus the one before that, since a reply carries the state from before the command it
answers (two cycles before; zero before the first). The log says which (metadata
`observer_torque_lag`); replay pairs the same rows and calls the same observer code, so a replay with
the run's own settings gives back its estimates to rounding.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.errors import HilctlError, LogError
from hilctl.log import RunLog
from hilctl.log_format import METADATA_CRC, TORQUE_LAG
from hilctl.log_reader import LogData, read_log
from hilctl.profile import LoadedProfile, profile_from_data
from hilctl.registry import CONTROLLERS

RESIDUAL_WINDOW_S = 0.04  # the smoothing fit's span for the residual: ±20 ms, well under the motion's periods
RESIDUAL_ORDER = 3


@dataclass
class Replayed:
    """A replay's cycles (every field of the log it writes) and what it replayed."""

    fields: dict[str, np.ndarray]  # name -> (N, joints)
    metadata: dict[str, str]
    k: np.ndarray
    t: np.ndarray
    events: list[dict]
    compute_s: float  # the observer and controller passes alone


@dataclass
class ReplayResult:
    log_path: Path
    cycles: int
    simulated_s: float
    wall_s: float  # reading, replaying and writing
    replayed: Replayed


def torque_lag(log: LogData) -> int:
    """Logged cycles between a torque's tau_applied row and the observer update that took it."""
    text = log.metadata.get(TORQUE_LAG)
    if text is None:  # a log from before the key: the plant says it
        return 2 if log.metadata.get("plant") == "can" else 1
    try:
        lag = int(text)
    except ValueError:
        lag = -1
    if lag not in (1, 2):
        raise LogError(f"{log.path}: metadata {TORQUE_LAG} = {text!r}: expected 1 or 2")
    return lag


def check_pairable(log: LogData) -> None:
    """Every cycle the observer saw is in the log, in order: else the pairs would be wrong from the gap on."""
    where = str(log.path)
    if len(log.k) < 2:
        raise LogError(f"{where}: {len(log.k)} cycle(s) logged: nothing to replay")
    dropped = [e for e in log.events if e.get("reason") == "dropped"]
    if dropped:
        raise LogError(f"{where}: {dropped[0].get('detail', 'cycles were dropped')}: the observer's inputs "
                       "cannot be paired across the gaps")
    steps = np.diff(log.k)
    if np.all(steps == 1):
        return
    # A real-time run skips k over missed periods without skipping an observer update; its timing says so.
    missed = log.timing.get("missed")
    if missed is not None and missed.size == log.k.size and np.array_equal(steps, 1 + missed[1:]):
        return
    at = int(np.flatnonzero(steps != 1)[0])
    raise LogError(f"{where}: cycle {log.k[at]} is followed by cycle {log.k[at + 1]} (the log is damaged or "
                   "cycles were lost): the observer's inputs cannot be paired across the gap")


def observer_torques(tau_applied: np.ndarray, lag: int) -> np.ndarray:
    """Row i: the torque the observer update of logged cycle i took (zero where it is before the run)."""
    u = np.zeros_like(tau_applied)
    u[lag:] = tau_applied[:-lag]
    return u


def source_profile(log: LogData, sets: list[str] = (), observer: str | None = None,
                   options: dict | None = None) -> LoadedProfile:
    """The run's own resolved profile (from its metadata) under --set overrides, --observer and options
    ({dotted key: (label, value)}, as load_profile's)."""
    text = log.metadata.get("profile")
    try:
        data = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        data = None
    if not isinstance(data, dict):
        raise LogError(f"{log.path}: its metadata holds no readable profile: not a log of `hilctl run`")
    source = Path(log.metadata.get("profile_source", str(log.path)))
    options = {**(options or {}), "observer.kind": (f"--observer {observer}", observer)}
    return profile_from_data(data, source, list(sets), options)


def smoothed_derivatives(q: np.ndarray, dt: float, window_s: float = RESIDUAL_WINDOW_S,
                         order: int = RESIDUAL_ORDER) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, q̇, q̈) at each sample from a least-squares polynomial fit over a centred window
    (Savitzky–Golay); NaN within half a window of either end, where the window does not fit."""
    half = max(order, round(window_s / dt / 2))
    offsets = np.arange(-half, half + 1)
    fit = np.linalg.pinv(np.vander(offsets, order + 1, increasing=True))  # rows: polynomial coefficients
    out = [np.full(q.shape, np.nan) for _ in range(3)]
    if len(q) < 2 * half + 1:
        return tuple(out)
    windows = np.lib.stride_tricks.sliding_window_view(q, 2 * half + 1, axis=0)  # (N − 2h, n, 2h + 1)
    for d, scale in ((0, 1.0), (1, 1.0 / dt), (2, 2.0 / dt**2)):  # c_d · d! / dt^d
        out[d][half:-half] = windows @ fit[d] * scale
    return tuple(out)


def residual(model, q_meas: np.ndarray, torques: np.ndarray, dt: float) -> np.ndarray:
    """The nominal model's inverse-dynamics residual M0(q)·q̈ + n0(q, q̇) − τ along the measured motion
    (N·m): what an observer's d̂ = M0·â estimates where there is no ground truth. `torques` row i is the
    torque over the period ending at sample i, so the torque at the sample is the mean of i's and i+1's."""
    import pinocchio as pin

    q, qd, qdd = smoothed_derivatives(q_meas, dt)
    tau = np.full_like(torques, np.nan)
    tau[:-1] = 0.5 * (torques[:-1] + torques[1:])
    data = model.createData()
    out = np.full(q.shape, np.nan)
    for i in np.flatnonzero(np.isfinite(q).all(axis=1) & np.isfinite(qdd).all(axis=1)):
        out[i] = pin.rnea(model, data, q[i], qd[i], qdd[i])
    return out - tau


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def replay_log(log: LogData, sets: list[str] = (), observer: str | None = None,
               controller: str | None = None, lp: LoadedProfile | None = None) -> Replayed:
    """Replay one read log: the observer of its profile (under sets, observer; or of `lp`, a profile
    resolved already), the controller open loop."""
    from hilctl.builders import load_robot, make_controller, make_observer
    from hilctl.observers import NominalDynamics

    check_pairable(log)
    lp = lp or source_profile(log, sets, observer)
    p = lp.profile
    controller = controller or log.metadata.get("controller") or p.controllers[0]
    if controller not in CONTROLLERS:
        raise HilctlError(f"--controller {controller}: unknown strategy; known: {', '.join(CONTROLLERS)}")
    robot = load_robot(lp)
    n = robot.n
    f = log.fields
    if f["q_meas"].shape[1] != n:
        raise LogError(f"{log.path}: {f['q_meas'].shape[1]} joints in the log, its profile's robot has {n}")
    kind = p.observer_for(controller)
    dt = 1.0 / p.rate_hz
    obs = make_observer(kind, p, robot, dt)
    ctrl = make_controller(controller, lp, robot)
    inertia_times = NominalDynamics(robot.nominal).inertia_times
    y = np.ascontiguousarray(f["q_meas"])
    u = observer_torques(np.ascontiguousarray(f["tau_applied"]), torque_lag(log))
    ref = [np.ascontiguousarray(f[name]) for name in ("q_des", "qd_des", "qdd_des")]
    N = len(y)
    est = np.empty((N, 3, n))
    started = time.perf_counter()
    obs.update(y[0], u[0])  # the compilation pass the loop makes (compile_kernels) before its reset
    obs.reset(y[0])
    est[0] = obs.state
    update = obs.update
    periods = np.diff(log.k).tolist()  # more than one over a real-time run's skipped periods, as the loop's
    for i in range(1, N):
        update(y[i], u[i], periods[i - 1])
        est[i] = obs.state
    d_hat, e, s, tau_c = (np.empty((N, n)) for _ in range(4))
    compute = ctrl.compute
    for i in range(N):
        q_hat, qd_hat, a_hat = est[i]
        tau_c[i], e[i], s[i] = compute(ref[0][i], ref[1][i], ref[2][i], q_hat, qd_hat, a_hat)
        d_hat[i] = inertia_times(q_hat, a_hat)
    compute_s = time.perf_counter() - started
    fields = {name: f[name] for name in CYCLE_FIELDS}
    fields |= {"q_hat": est[:, 0], "qd_hat": est[:, 1], "a_hat": est[:, 2], "d_hat": d_hat, "e": e, "s": s,
               "tau_ctrl": tau_c}
    if log.has_truth():
        fields |= {name: f[name] for name in TRUTH_FIELDS}
    else:
        fields["d_residual"] = residual(robot.nominal, y, u, dt)
    resolved = p.model_copy(deep=True)
    resolved.controllers = [controller]
    resolved.observer.kind = kind
    meta = {k: v for k, v in log.metadata.items() if k != METADATA_CRC}
    meta |= {
        "profile": yaml.safe_dump(resolved.model_dump(mode="json"), sort_keys=False),
        "controller": controller,
        "observer": kind,
        "replay_of": str(log.path),
        "replay_of_sha256": sha256(log.path) if Path(log.path).is_file() else "",
        "replay_of_observer": log.metadata.get("observer", ""),
        "replay_of_controller": log.metadata.get("controller", ""),
        "replay_sets": json.dumps(list(sets)),
        # Nothing a replay computes acted on the arm: tau_applied is the run's; tau_ctrl, e and s are what
        # this controller would have commanded on these estimates.
        "open_loop": "tau_ctrl,e,s",
        "command": " ".join(sys.argv),
    }
    if "d_residual" in fields:
        meta["residual_window_s"] = repr(RESIDUAL_WINDOW_S)
    events = [dict(e) for e in log.events]
    events.append({"t": 0.0, "kind": "info", "reason": "replay",
                   "detail": f"replay of {log.path} through {kind} and {controller} (open loop)"})
    return Replayed(fields, meta, log.k, log.t, events, compute_s)


def default_path(source: Path, observer: str, controller: str) -> Path:
    """Beside the source: NAME-replay-OBSERVER[-CONTROLLER].mcap, the first free name."""
    stem = f"{source.stem}-replay-{observer}-{controller}"[:200]
    path, i = source.with_name(f"{stem}.mcap"), 2
    while path.exists() or path.is_symlink():
        path, i = source.with_name(f"{stem}-{i}.mcap"), i + 1
    return path


def write_replay(replayed: Replayed, path: Path) -> None:
    fields = replayed.fields
    extra = tuple(name for name in fields if name not in CYCLE_FIELDS and name not in TRUTH_FIELDS)
    truth = all(name in fields for name in TRUTH_FIELDS)
    n = fields["q_meas"].shape[1]
    with RunLog(path, n, truth, replayed.metadata, lossless=True, extra_fields=extra) as log:
        for event in replayed.events:
            if event.get("kind") == "start":
                log.event(event["t"], "start", event.get("reason", ""), event.get("detail", ""))
        values = np.stack([fields[name] for name in log.fields], axis=1)
        log.write_cycles(replayed.k, replayed.t, values)
        for event in replayed.events:
            if event.get("kind") != "start":
                log.event(float(event.get("t", 0.0)), event.get("kind", "info"), str(event.get("reason", "")),
                          str(event.get("detail", "")))


def replay(source: Path, sets: list[str] = (), observer: str | None = None, controller: str | None = None,
           out: Path | None = None) -> ReplayResult:
    """`hilctl replay`: read, replay, write a new log."""
    started = time.perf_counter()
    log = read_log(source)
    if log.warnings:
        raise LogError(f"{log.warnings[0]}: replay needs the whole run")
    replayed = replay_log(log, sets, observer, controller)
    path = out or default_path(Path(source), replayed.metadata["observer"], replayed.metadata["controller"])
    write_replay(replayed, path)
    t = replayed.t
    simulated = float(t[-1] - t[0]) + 1.0 / float(replayed.metadata.get("rate_hz", "1000"))
    return ReplayResult(path, len(t), simulated, time.perf_counter() - started, replayed)
