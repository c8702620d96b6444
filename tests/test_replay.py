"""Counterfactual replay (hilctl.replay): a recorded run through the same observer code again.

The promise tested: replaying a log with its own settings gives back its logged estimates — here bit for
bit, far inside the 1e-9 asked — for every observer, on simulated logs and on emulated-CAN logs (lockstep,
so the same on any machine), and only with the pairing the loop used (the lag of one command on a bus)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from cli_calls import check_contract, invoke, one_error_line

from hilctl.cycle_codec import TRUTH_FIELDS
from hilctl.errors import LogError
from hilctl.experiment import Experiment
from hilctl.log_format import TORQUE_LAG
from hilctl.log_reader import read_log
from hilctl.profile import load_profile
from hilctl.replay import observer_torques, replay_log, smoothed_derivatives

OBSERVERS = ("none", "eso", "ekf-eso", "kf-eso")
ESTIMATES = ("q_hat", "qd_hat", "a_hat")


def recorded(tmp_path: Path, profile: str, observer: str, *overrides: str, duration: float = 0.5):
    lp = load_profile(profile, [f"log.dir={tmp_path}", f"duration_s={duration}", f"observer.kind={observer}",
                                *overrides])
    emulate = "lockstep" if lp.profile.plant.kind == "can" else False
    result = Experiment(lp, "e-e-nftsmc", emulate=emulate).run()
    assert not result.outcome.fault, result.outcome.reason
    return read_log(result.log_path)


def max_gap(a: dict, b: dict, names) -> float:
    return max(float(np.max(np.abs(a[name] - b[name]))) for name in names)


@pytest.mark.parametrize("observer", OBSERVERS)
@pytest.mark.parametrize("profile, lag", [("sim", 1), ("canbus", 2)])
def test_a_replay_with_the_runs_own_settings_gives_back_its_estimates(tmp_path, profile, lag, observer):
    log = recorded(tmp_path, profile, observer)
    assert log.metadata[TORQUE_LAG] == str(lag)
    replayed = replay_log(log)
    assert replayed.metadata["observer"] == observer
    # The estimates move (the run tracked a moving reference), so matching them is not matching zeros.
    assert np.ptp(log.fields["q_hat"], axis=0).min() > 1e-3
    assert max_gap(replayed.fields, log.fields, ESTIMATES) <= 1e-9
    # The controller, evaluated open loop on the same estimates, gives back what the run commanded.
    assert max_gap(replayed.fields, log.fields, ("d_hat", "e", "s", "tau_ctrl")) <= 1e-9
    assert np.array_equal(replayed.fields["tau_applied"], log.fields["tau_applied"])


@pytest.mark.parametrize("observer", ["ekf-eso", "kf-eso"])
def test_on_a_bus_only_the_lagged_pairing_reproduces_the_run(tmp_path, observer):
    """The same log replayed as if the state were measured under the command just sent (the simulated
    pairing) drifts away from the logged estimates: the lag is what makes the reproduction exact."""
    log = recorded(tmp_path, "canbus", observer)
    wrong = dataclasses.replace(log, metadata={**log.metadata, TORQUE_LAG: "1"})
    assert max_gap(replay_log(wrong).fields, log.fields, ("a_hat",)) > 1e-3


def test_the_torques_an_observer_took_are_the_applied_ones_lagged():
    tau = np.arange(12.0).reshape(4, 3)
    assert np.array_equal(observer_torques(tau, 1), [[0, 0, 0], [0, 1, 2], [3, 4, 5], [6, 7, 8]])
    assert np.array_equal(observer_torques(tau, 2), [[0, 0, 0], [0, 0, 0], [0, 1, 2], [3, 4, 5]])


def test_another_bandwidth_changes_the_estimates_and_the_log_says_what_was_replayed(tmp_path):
    log = recorded(tmp_path, "sim", "ekf-eso")
    replayed = replay_log(log, ["observer.kalman.omega0=20"])
    assert max_gap(replayed.fields, log.fields, ("a_hat",)) > 1e-2
    meta = replayed.metadata
    assert meta["replay_of"] == str(log.path) and len(meta["replay_of_sha256"]) == 64
    assert "omega0: 20" in meta["profile"] and meta["replay_sets"] == '["observer.kalman.omega0=20"]'
    assert meta["open_loop"] == "tau_ctrl,e,s"


def test_a_gap_in_the_cycles_is_refused(tmp_path):
    log = recorded(tmp_path, "sim", "kf-eso", duration=0.1)
    keep = np.arange(len(log.k)) != 40
    holed = dataclasses.replace(log, k=log.k[keep], t=log.t[keep], fields={k: v[keep] for k, v in log.fields.items()})
    with pytest.raises(LogError, match="cycle 39 is followed by cycle 41"):
        replay_log(holed)


def test_the_smoothed_derivatives_of_a_cubic_are_exact():
    t = np.arange(200) * 1e-3
    q = np.stack([1 + 2 * t - 3 * t**2 + 4 * t**3, np.sin(0 * t)], axis=1)
    p, v, a = smoothed_derivatives(q, 1e-3)
    inner = np.isfinite(p[:, 0])
    assert inner.sum() == 200 - 40 and np.isnan(p[:20]).all() and np.isnan(p[-20:]).all()
    np.testing.assert_allclose(p[inner, 0], q[inner, 0], atol=1e-12)
    np.testing.assert_allclose(v[inner, 0], (2 - 6 * t + 12 * t**2)[inner], atol=1e-9)
    np.testing.assert_allclose(a[inner, 0], (-6 + 24 * t)[inner], atol=1e-6)


def test_without_ground_truth_the_replay_is_held_to_the_inverse_dynamics_residual(tmp_path):
    """A noise-free simulated run with the paper's disturbance and model error, its truth taken away as on
    hardware: the residual from the measured motion agrees with the true lumped disturbance d_true."""
    log = recorded(tmp_path, "sim", "ekf-eso", "plant.noise_std=0", duration=1.0)
    blind = dataclasses.replace(log, fields={k: v for k, v in log.fields.items() if k not in TRUTH_FIELDS})
    residual = replay_log(blind).fields["d_residual"]
    d_true = log.fields["d_true"]
    # Past the first 0.2 s: the start's torque transient changes faster than the fit's ±20 ms window follows
    # (errors of up to 1.4 N·m there, against < 0.011 N·m from 0.2 s on, measured).
    inner = np.isfinite(residual).all(axis=1) & (log.t > 0.2)
    assert inner.sum() > 700
    scale = np.abs(d_true[inner]).max(axis=0)
    assert np.all(np.abs(residual[inner] - d_true[inner]).max(axis=0) <= 0.02 * scale + 1e-3)


def test_replay_through_the_cli_writes_a_log_that_report_and_compare_read(tmp_path):
    log = recorded(tmp_path, "canbus", "ekf-eso")
    out = tmp_path / "replayed.mcap"
    call = invoke("replay", str(log.path), "--set", "observer.kalman.omega0=80", "--controller", "ctc-pd",
                  "--out", str(out), cwd=tmp_path)
    check_contract(call)
    assert call.code == 0 and call.out.strip().splitlines()[-1] == f"log: {out}"
    replayed = read_log(out)
    assert replayed.metadata["controller"] == "ctc-pd" and replayed.metadata["replay_of"] == str(log.path)
    assert np.array_equal(replayed.fields["tau_applied"], log.fields["tau_applied"])
    assert max_gap(replayed.fields, log.fields, ("tau_ctrl",)) > 1e-3  # another law, open loop
    report = invoke("report", str(out), "--json", "-", cwd=tmp_path)
    check_contract(report)
    assert report.code == 0 and '"observer_reference": "truth"' in report.out
    check_contract(invoke("compare", str(log.path), str(out), cwd=tmp_path))


def test_replay_of_a_missing_or_foreign_file_is_one_line(tmp_path):
    one_error_line(invoke("replay", str(tmp_path / "nope.mcap"), cwd=tmp_path), "nope.mcap")
    (tmp_path / "text.mcap").write_text("not a log")
    one_error_line(invoke("replay", str(tmp_path / "text.mcap"), cwd=tmp_path), "text.mcap")
    log = recorded(tmp_path, "sim", "none", duration=0.05)
    one_error_line(invoke("replay", str(log.path), "--observer", "kalman", cwd=tmp_path), "'--observer'",
                   "'kalman' is not one of 'auto', 'none', 'eso', 'ekf-eso', 'kf-eso'")
    one_error_line(invoke("replay", str(log.path), "--controller", "pid", cwd=tmp_path), "'--controller'",
                   "'pid' is not one of 'nftsmc'")


def test_a_replay_sweep_tunes_an_observer_on_one_recording_and_resumes(tmp_path):
    """Three bandwidths over one emulated-CAN recording: the row at the run's own ω0 holds the recording's
    own observer errors (replay reproduces it), the others differ, the report ranks by estimation error,
    and the same command again finds every point finished."""
    from hilctl.report import analyse
    from hilctl.sweep_report import summarise

    log = recorded(tmp_path, "canbus", "ekf-eso", "transient_s=0.5", duration=1.0)
    args = ["sweep", "--replay", str(log.path), "--grid", "observer.kalman.omega0=20,40,80", "--out",
            str(tmp_path / "tune"), "-j", "1"]
    first = invoke(*args, cwd=tmp_path)
    check_contract(first)
    assert first.code == 0, first.err
    summary = summarise(tmp_path / "tune")
    assert summary.metric == "rms_d_error_after" and summary.manifest["replay_of"]["log"] == str(log.path.resolve())
    by_omega = {float(g.params["observer.kalman.omega0"]): g for g in summary.groups}
    own = analyse(log).observer["rms_d_error_after"].mean()
    assert by_omega[40.0].mean == pytest.approx(own, rel=1e-12)
    assert abs(by_omega[20.0].mean - own) > 1e-3 * own and abs(by_omega[80.0].mean - own) > 1e-3 * own
    assert summary.best is min(summary.groups, key=lambda g: g.mean)
    assert len(list((tmp_path / "tune" / "logs").glob("*.mcap"))) == 3
    again = invoke(*args, cwd=tmp_path)
    assert again.code == 0 and "3 already finished" in again.out


def test_a_replay_sweep_refuses_what_a_recording_fixes(tmp_path):
    log = recorded(tmp_path, "sim", "kf-eso", duration=0.05)
    grid = ["--grid", "observer.kalman.omega0=20,40"]
    one_error_line(invoke("sweep", "--replay", str(log.path), *grid, "--seeds", "3", cwd=tmp_path), "--seeds")
    one_error_line(invoke("sweep", "--replay", str(log.path), *grid, "-p", "sim", cwd=tmp_path), "--profile")
    one_error_line(invoke("sweep", "--replay", str(tmp_path / "none.mcap"), *grid, cwd=tmp_path), "none.mcap")
