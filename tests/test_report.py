"""Reports and comparisons: each metric against hand-computed values on synthetic signals, then the
commands on real runs, a log cut short, and damaged input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_calls import hilctl
from mcap.reader import make_reader
from mcap.writer import Writer

from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.experiment import Experiment
from hilctl.log_reader import LogData, read_log
from hilctl.profile import load_profile
from hilctl.report import (
    METRICS,
    analyse,
    compare,
    improvement_pct,
    mean_abs,
    rms,
    settling_time,
    time_at_limit,
    total_variation_per_s,
)

# --- metrics on synthetic signals ------------------------------------------------------------------

def test_rms_and_mean_abs_by_hand():
    e = np.array([[3.0, 1.0], [-4.0, -1.0]])
    np.testing.assert_allclose(rms(e), [np.sqrt(12.5), 1.0])
    np.testing.assert_allclose(mean_abs(e), [3.5, 1.0])
    assert np.all(np.isnan(rms(np.zeros((0, 2)))))


def test_settling_time_is_the_first_time_after_which_the_error_stays_inside():
    t = np.arange(10.0)
    abs_e = np.array([
        [10, 8, 6, 0.4, 0.3, 0.6, 0.2, 0.1, 0.1, 0.1],  # leaves the band again at t = 5: settles at 6
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1],  # outside at the end: never settles
        [0.1] * 10,  # always inside: settled from the start
    ]).T
    np.testing.assert_equal(settling_time(t, abs_e, np.full(3, 0.5)), [6.0, np.nan, 0.0])


def test_settling_time_in_the_papers_5_percent_sense():
    """|e| = e^(−t): within 5 % of its peak (1) from t = ln 20 ≈ 2.9957 s, i.e. the next sample."""
    t = np.arange(0, 10, 1e-3)
    abs_e = np.exp(-t)[:, None]
    (settle,) = settling_time(t, abs_e, 0.05 * abs_e.max(axis=0))
    assert settle == pytest.approx(np.log(20), abs=1e-3) and settle >= np.log(20)


def test_total_variation_of_one_sine_period_is_four_amplitudes_per_second():
    t = np.linspace(0.0, 2.0, 20001)
    tau = np.column_stack([np.sin(2 * np.pi * t), 3.0 * np.sin(np.pi * t)])
    # sin 2πt over 2 s: two periods, 4 per period → 8 over 2 s = 4 /s; 3 sin πt: one period of 12 → 6 /s.
    np.testing.assert_allclose(total_variation_per_s(t, tau), [4.0, 6.0], rtol=1e-6)


def test_time_at_the_torque_limit():
    tau = np.zeros((100, 2))
    tau[10:40, 0] = 5.0  # 30 samples at +limit
    tau[50:55, 1] = -2.0  # 5 at −limit
    tau[60, 1] = 1.999  # just below: not at the limit
    np.testing.assert_allclose(time_at_limit(np.arange(100) * 0.01, tau, np.array([5.0, 2.0]), 0.01), [0.3, 0.05])
    assert np.all(np.isnan(time_at_limit(np.zeros(3), tau[:3], None, 0.01)))


def test_improvement_is_the_relative_reduction_from_the_baseline():
    np.testing.assert_allclose(improvement_pct(np.array([2.0, 1.0, 4.0]), np.array([0.5, 1.5, 4.0])),
                               [75.0, -50.0, 0.0])
    assert np.isnan(improvement_pct(np.array([0.0]), np.array([1.0]))[0])


def synthetic_log(truth: bool, n: int = 3000, dt: float = 1e-3, transient: str = "1.0") -> LogData:
    t = np.arange(n) * dt
    names = CYCLE_FIELDS + (TRUTH_FIELDS if truth else ())
    f = {name: np.zeros((n, 2)) for name in names}
    f["q_des"][:] = np.sin(t)[:, None]
    f["q_meas"][:] = f["q_des"] - 0.01  # measured error: 10 mrad everywhere
    if truth:
        f["q_true"][:] = f["q_des"] - 0.002 * np.exp(-t)[:, None]  # true error 2·e^(−t) mrad
        f["d_true"][:] = 1.0
        f["d_hat"][:] = 1.1
    f["tau_applied"][:] = np.array([3.0, -4.0])
    meta = {"controller": "nftsmc", "observer": "none", "transient_s": transient, "torque_limit": "3.0,10.0",
            "joint_names": "a_joint,b_joint"}
    return LogData(Path("synthetic.mcap"), meta, np.arange(n), t, f, [], True)


def test_errors_are_taken_against_the_true_position_where_the_log_has_it():
    with_truth, without = analyse(synthetic_log(True)), analyse(synthetic_log(False))
    assert with_truth.error_reference == "q_true" and without.error_reference == "q_meas"
    np.testing.assert_allclose(without.metrics["mean_abs_e"], 0.01)
    t = np.arange(3000) * 1e-3
    np.testing.assert_allclose(with_truth.metrics["mean_abs_e"], np.mean(0.002 * np.exp(-t)))
    np.testing.assert_allclose(with_truth.metrics["mean_abs_e_after"], np.mean(0.002 * np.exp(-t[t >= 1.0])))
    np.testing.assert_allclose(with_truth.metrics["max_abs_e"], 0.002)
    np.testing.assert_allclose(with_truth.observer["rms_d_error"], 0.1)
    assert without.observer is None
    # The applied torque: constant 3 and −4 N·m, the first joint at its 3 N·m limit for the whole run.
    np.testing.assert_allclose(with_truth.metrics["rms_tau"], [3.0, 4.0])
    np.testing.assert_allclose(with_truth.metrics["tau_variation_per_s"], [0.0, 0.0])
    np.testing.assert_allclose(with_truth.metrics["time_at_limit_s"], [3.0, 0.0])
    assert with_truth.joint_names == ["a_joint", "b_joint"] and with_truth.transient_s == 1.0
    assert analyse(synthetic_log(True), transient_s=2.5).transient_s == 2.5


def test_compare_gives_each_runs_improvement_over_the_baseline():
    a, b = analyse(synthetic_log(False)), analyse(synthetic_log(True))
    comp = compare([a, b], baseline=0)
    assert comp.baseline == comp.labels[0] and set(comp.improvement) == {comp.labels[1]}
    for m in METRICS:
        np.testing.assert_allclose(comp.improvement[comp.labels[1]][m],
                                   improvement_pct(a.metrics[m], b.metrics[m]), equal_nan=True)
    assert comp.labels[0] != comp.labels[1]  # same controller twice: labels made unique by file


# --- the commands on real runs ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory):
    """The paper profile's three strategies, 2.5 s each, through `hilctl run` (which ends with compare)."""
    folder = tmp_path_factory.mktemp("paper")
    call = hilctl("run", "--profile", "paper", "--duration", "2.5", "--set", f"log.dir={folder}", cwd=folder)
    assert call.code == 0, call.err
    logs = {p.stem.rsplit("-paper-", 1)[1]: p for p in folder.glob("*.mcap")}
    assert set(logs) == {"nftsmc", "e-nftsmc", "e-e-nftsmc"}
    return call, logs, folder


def test_a_multi_strategy_run_ends_with_the_comparison(paper_runs):
    call, logs, folder = paper_runs
    assert "comparison" in call.out and "baseline: nftsmc" in call.out and "vs base" in call.out
    (figures,) = folder.glob("*-compare")
    assert str(figures.name) in call.out
    assert {p.name for p in figures.glob("*.png")} >= {"tracking.png", "error.png", "torque.png"}


def test_report_json_matches_the_run_and_an_independent_computation(paper_runs, tmp_path):
    _, logs, _ = paper_runs
    out = tmp_path / "r.json"
    call = hilctl("report", logs["e-e-nftsmc"], "--json", out, cwd=tmp_path)
    assert call.code == 0, call.err
    assert "tracking and torque" in call.out and "observer estimation error" in call.out
    doc = json.loads(out.read_text())
    assert doc["error_reference"] == "q_true" and doc["cycles"] == 2500 and doc["complete"] is True
    assert doc["config"]["controller"] == "e-e-nftsmc" and doc["config"]["observer"] == "ekf-eso"
    assert set(doc["metrics"]) == set(METRICS) and len(doc["joints"]) == 6
    assert doc["timing"] is None and [e["kind"] for e in doc["events"]] == ["start", "stop"]
    log = read_log(logs["e-e-nftsmc"])
    e = log.fields["q_des"] - log.fields["q_true"]
    np.testing.assert_allclose(doc["metrics"]["rms_e"], np.sqrt(np.mean(e**2, axis=0)), rtol=1e-12)
    np.testing.assert_allclose(doc["metrics"]["max_abs_e"], np.abs(e).max(axis=0), rtol=1e-12)
    after = log.t >= 2.0
    np.testing.assert_allclose(doc["metrics"]["mean_abs_e_after"], np.abs(e[after]).mean(axis=0), rtol=1e-12)


def test_report_of_a_run_equals_the_runs_own_summary(tmp_path):
    """Two independent computations of the same figures: the loop's running statistics and the report."""
    result = Experiment(load_profile("sim", [f"log.dir={tmp_path}", "duration_s=2.5"]), "e-nftsmc").run()
    rep = analyse(read_log(result.log_path))
    np.testing.assert_allclose(rep.metrics["rms_e"], result.summary.rms_e, rtol=1e-9)
    np.testing.assert_allclose(rep.metrics["max_abs_e"], result.summary.max_e, rtol=1e-12)
    np.testing.assert_allclose(rep.metrics["mean_abs_e_after"], result.summary.mean_e_after, rtol=1e-9)
    np.testing.assert_allclose(rep.metrics["rms_tau"], result.summary.rms_tau, rtol=1e-9)


def test_compare_three_runs_with_a_named_baseline(paper_runs, tmp_path):
    _, logs, _ = paper_runs
    out, figures = tmp_path / "c.json", tmp_path / "figs"
    order = ["nftsmc", "e-nftsmc", "e-e-nftsmc"]
    call = hilctl("compare", *(logs[k] for k in order), "--baseline", "e-nftsmc", "--json", out, "--plot", figures,
                  cwd=tmp_path)
    assert call.code == 0, call.err
    doc = json.loads(out.read_text())
    assert doc["baseline"] == "e-nftsmc" and [r["label"] for r in doc["runs"]] == order
    assert set(doc["improvement_pct"]) == {"nftsmc", "e-e-nftsmc"}
    metrics = {r["label"]: r["metrics"] for r in doc["runs"]}
    for label in ("nftsmc", "e-e-nftsmc"):
        for m in ("mean_abs_e", "rms_tau"):
            base, run = np.array(metrics["e-nftsmc"][m]), np.array(metrics[label][m])
            np.testing.assert_allclose(doc["improvement_pct"][label][m], (base - run) / base * 100)
    assert {p.name for p in figures.glob("*.png")} >= {"tracking.png", "error.png", "torque.png", "error_bars.png"}
    assert str(figures) in call.out


def test_compare_rejects_an_unknown_baseline(paper_runs, tmp_path):
    _, logs, _ = paper_runs
    call = hilctl("compare", logs["nftsmc"], logs["e-nftsmc"], "--baseline", "nope", cwd=tmp_path)
    assert call.code == 2 and "--baseline nope" in call.err and "Traceback" not in call.err


def test_report_writes_figures(paper_runs, tmp_path):
    _, logs, _ = paper_runs
    call = hilctl("report", logs["e-e-nftsmc"], "--plot", tmp_path / "figs", cwd=tmp_path)
    assert call.code == 0, call.err
    names = {p.name for p in (tmp_path / "figs").glob("*.png")}
    assert names == {"tracking.png", "error.png", "torque.png", "disturbance.png", "error_bars.png"}


# --- damaged input ---------------------------------------------------------------------------------

def test_a_log_cut_at_60_percent_is_reported_from_its_complete_chunks(paper_runs, tmp_path):
    _, logs, _ = paper_runs
    raw = logs["e-e-nftsmc"].read_bytes()
    cut = int(len(raw) * 0.6)
    torn = tmp_path / "killed.mcap"
    torn.write_bytes(raw[:cut])
    # Independently: the cycles in the chunks that lie wholly before the cut, from the intact index.
    with open(logs["e-e-nftsmc"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        intact = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
        last = max(c.message_end_time for c in intact)
        expected = sum(1 for _, ch, m in reader.iter_messages(topics=["/hil/cycle"]) if m.log_time <= last)
    assert 0 < expected < 2500
    out = tmp_path / "r.json"
    call = hilctl("report", torn, "--json", out, cwd=tmp_path)
    assert call.code == 0, call.err
    assert f"recovered {expected} cycles" in call.err and "cut short" in call.err
    doc = json.loads(out.read_text())
    assert doc["cycles"] == expected and doc["complete"] is False


def _mcap_without_hilctl_channels(path: Path) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("other", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, 0, b"{}", 0)
        w.finish()


@pytest.mark.parametrize("case", ["missing", "empty", "not-mcap", "foreign-mcap"])
def test_damaged_input_is_one_line_and_exit_code_2(tmp_path, case):
    path = tmp_path / f"{case}.mcap"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "not-mcap":
        path.write_text("hello, this is not a log\n")
    elif case == "foreign-mcap":
        _mcap_without_hilctl_channels(path)
    for args in (["report", path], ["compare", path, path]):
        call = hilctl(*args, cwd=tmp_path)
        assert call.code == 2, (case, call.out, call.err)
        lines = call.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("hilctl: error:") and str(path) in lines[0]
        assert "Traceback" not in call.err
