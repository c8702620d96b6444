"""The report and compare figures: every returned path is a PNG of the promised size, the set of
files follows what the log has, odd logs (no cycles, one cycle, NaN, 1 or 5 joints, no truth) do
not crash, and the display decimation keeps every bucket's extremes."""

import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from hilctl import plots
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.log_reader import LogData, read_log
from hilctl.plots import compare_figures, decimate, report_figures

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ALL = {"tracking.png", "error.png", "torque.png", "disturbance.png", "error_bars.png"}


def synthetic_log(n_cycles: int, n_joints: int = 6, truth: bool = True, observer: bool = True,
                  metadata: dict | None = None, seed: int = 0) -> LogData:
    rng = np.random.default_rng(seed)
    t = np.arange(n_cycles) * 1e-3
    q_des = np.sin(t)[:, None] * np.ones(n_joints)
    q = q_des - 0.01 * np.exp(-5 * t)[:, None] + 1e-4 * rng.standard_normal((n_cycles, n_joints))
    tau = 20 * np.cos(t)[:, None] + rng.choice([-3.0, 3.0], (n_cycles, n_joints))  # chattering
    d = np.sin(np.pi * t)[:, None] * np.ones(n_joints)
    fields = {name: np.zeros((n_cycles, n_joints)) for name in CYCLE_FIELDS + (TRUTH_FIELDS if truth else ())}
    fields.update(q_des=q_des, q_meas=q, q_hat=q, tau_ctrl=tau * 1.1, tau_applied=tau,
                  d_hat=d * 0.9 if observer else np.zeros_like(d))
    if truth:
        fields.update(q_true=q, d_true=d)
    meta = {"controller": "e-e-nftsmc" if observer else "nftsmc", "observer": "ekf-eso" if observer else "none",
            "joint_names": ",".join(f"j{i + 1}_joint" for i in range(n_joints)),
            "torque_limit": ",".join(["150.0"] * n_joints)}
    meta.update(metadata or {})
    return LogData(Path("synthetic.mcap"), meta, np.arange(n_cycles), t, fields, [], True)


def check_pngs(paths: list[Path], out_dir: Path, expected: set[str]) -> None:
    assert {p.name for p in paths} == expected
    assert len(paths) == len(expected)
    height, width = (round(x * plots.DPI) for x in reversed(plots.FIGSIZE))
    for p in paths:
        assert p.parent == out_dir and p.is_file()
        assert p.read_bytes()[:8] == PNG_SIGNATURE
        assert imread(p).shape[:2] == (height, width)


# --- decimation ---------------------------------------------------------------------------------


def test_decimate_leaves_short_lines_alone():
    t, y = np.arange(100.0), np.random.default_rng(1).standard_normal(100)
    td, yd = decimate(t, y, max_points=100)
    assert np.array_equal(td, t) and np.array_equal(yd, y)


@pytest.mark.parametrize("n, max_points", [(600_000, 20_000), (100_003, 1000), (1001, 1000), (50, 4)])
def test_decimate_keeps_every_buckets_min_and_max_and_the_ends(n, max_points):
    rng = np.random.default_rng(n)
    t = np.arange(n) * 1e-3
    y = np.cumsum(rng.standard_normal(n))
    y[rng.integers(1, n - 1, 20)] += rng.choice([-1e3, 1e3], 20)  # isolated spikes must survive
    y[n // 3 : n // 3 + 7] = np.nan  # a few NaNs inside one bucket are skipped
    td, yd = decimate(t, y, max_points)
    assert len(td) == len(yd) <= max_points
    assert (td[0], td[-1]) == (t[0], t[-1]) and (yd[0], yd[-1]) == (y[0], y[-1])
    assert np.all(np.diff(td) >= 0)
    kept = set(td.tolist())
    size = math.ceil((n - 2) / ((max_points - 2) // 2))
    for start in range(1, n - 1, size):
        bucket, times = y[start : min(start + size, n - 1)], t[start : min(start + size, n - 1)]
        if np.all(np.isnan(bucket)):
            continue
        assert times[np.nanargmin(bucket)] in kept and times[np.nanargmax(bucket)] in kept
    assert np.nanmax(yd) == np.nanmax(y) and np.nanmin(yd) == np.nanmin(y)


def test_decimate_shows_a_long_nan_gap_and_checks_its_input():
    y = np.ones(100_000)
    y[40_000:60_000] = np.nan
    td, yd = decimate(np.arange(100_000.0), y, 1000)
    assert np.isnan(yd).sum() > 10 and np.all(yd[np.isfinite(yd)] == 1)
    with pytest.raises(ValueError):
        decimate(np.arange(3.0), np.arange(4.0))
    with pytest.raises(ValueError):
        decimate(np.arange(10.0), np.arange(10.0), max_points=3)


# --- figures ------------------------------------------------------------------------------------


def test_report_of_a_real_short_simulation(tmp_path):
    from hilctl.experiment import Experiment
    from hilctl.profile import load_profile

    lp = load_profile("sim", [f"log.dir={tmp_path / 'logs'}", "duration_s=0.2"])
    log = read_log(Experiment(lp, "e-e-nftsmc").run().log_path)
    out = tmp_path / "report"
    check_pngs(report_figures(log, out, "q_true", transient_s=0.1), out, ALL)


def test_report_without_truth_five_joints_nan_and_default_transient(tmp_path):
    log = synthetic_log(300, n_joints=5, truth=False, metadata={"transient_s": "0.05", "joint_names": ""})
    log.fields["q_meas"][100:120, 2] = np.nan
    log.fields["tau_applied"][:, 4] = np.nan  # a joint with no finite torque at all
    out = tmp_path / "a" / "b" / "report"  # parents are created
    paths = report_figures(log, out, "q_meas")
    check_pngs(paths, out, ALL - {"disturbance.png"})
    with pytest.raises(ValueError, match="q_true"):
        report_figures(log, out, "q_true")
    with pytest.raises(ValueError, match="error_reference"):
        report_figures(log, out, "q_hat")


def test_one_cycle_one_joint_writes_what_it_can(tmp_path):
    log = synthetic_log(1, n_joints=1, metadata={"torque_limit": "garbage"})
    # t = 0 only: nothing after a 1 s transient, so no error bars
    check_pngs(report_figures(log, tmp_path, "q_true", transient_s=1.0), tmp_path, ALL - {"error_bars.png"})


def test_zero_cycles_write_nothing(tmp_path):
    log = synthetic_log(0)
    assert report_figures(log, tmp_path / "r", "q_true", transient_s=0.0) == []
    assert compare_figures([("a", log), ("b", log)], tmp_path / "c", "q_true", 0.0) == []
    assert compare_figures([], tmp_path / "c", "q_true", 0.0) == []
    assert (tmp_path / "r").is_dir()


def test_compare_three_runs(tmp_path):
    # long enough to be decimated; one run without an observer (d_hat all zero), NaNs in another
    runs = [("nftsmc", synthetic_log(25_000, observer=False, seed=1)),
            ("e-nftsmc", synthetic_log(25_000, seed=2)),
            ("e-e-nftsmc", synthetic_log(20_000, seed=3))]
    runs[1][1].fields["d_hat"][5000:6000] = np.nan
    check_pngs(compare_figures(runs, tmp_path, "q_true", transient_s=2.0), tmp_path, ALL)


def test_error_bar_statistics_use_every_sample_after_the_transient():
    log = synthetic_log(5000)
    run = plots._Run("x", log, "q_true")
    mean, std = run.abs_error_after(2.0)
    e = np.abs(log.fields["q_des"] - log.fields["q_true"])[log.t >= 2.0]
    np.testing.assert_allclose(mean, e.mean(axis=0))
    np.testing.assert_allclose(std, e.std(axis=0))
    assert np.all(np.isnan(run.abs_error_after(10.0)[0]))
