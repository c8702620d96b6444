"""Monte Carlo over the model (hilctl.uncertainty): plant.uncertainty keys drawn per seed, into the true
arm, the plant, the run's metadata, a sweep's results.csv, and the sweep report's robustness envelopes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from cli_calls import hilctl, invoke, ok, one_error_line
from test_fast_forms import plain_rk4

from hilctl.builders import load_robot, make_plant
from hilctl.disturbance import Disturbance
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.profile import load_profile
from hilctl.uncertainty import draw, drawn_names

PER_LINK = "plant.uncertainty.mass_scale={uniform: [0.8, 1.2], per_link: true}"
ONE_FACTOR = "plant.uncertainty.inertia_scale={normal: [1.0, 0.05]}"


def uncertainty(*sets: str):
    return load_profile("sim", list(sets)).profile.plant.uncertainty


def test_draws_follow_from_the_seed_alone_and_each_key_from_its_own_stream():
    u = uncertainty(PER_LINK, ONE_FACTOR)
    a, b, other = draw(u, 7, 6), draw(u, 7, 6), draw(u, 8, 6)
    assert a.values == b.values and a.values != other.values
    assert list(a.values) == drawn_names(u, 6) == [*(f"plant.uncertainty.mass_scale.j{j}" for j in range(1, 7)),
                                                   "plant.uncertainty.inertia_scale"]
    # The mass draws do not move when another key is drawn too, or not at all.
    alone = draw(uncertainty(PER_LINK), 7, 6)
    assert all(alone.values[k] == a.values[k] for k in alone.values)
    assert np.array_equal(a["inertia_scale"], np.full(6, a.values["plant.uncertainty.inertia_scale"]))
    assert np.array_equal(a["viscous_scale"], np.ones(6)) and np.array_equal(a["disturbance_phase"], np.zeros(6))


def test_draws_fall_within_their_law():
    u = uncertainty(PER_LINK, ONE_FACTOR)
    masses = np.array([draw(u, s, 6)["mass_scale"] for s in range(400)])
    assert masses.min() >= 0.8 and masses.max() <= 1.2
    assert abs(masses.mean() - 1.0) < 0.01 and abs(masses.std() - 0.4 / np.sqrt(12)) < 0.01
    assert len(np.unique(masses[0])) == 6  # per link: six values, not one
    factors = np.array([draw(u, s, 6)["inertia_scale"][0] for s in range(400)])
    assert abs(factors.mean() - 1.0) < 0.01 and abs(factors.std(ddof=1) - 0.05) < 0.006


def test_the_true_arm_is_the_nominal_one_scaled_link_by_link():
    lp = load_profile("sim", [PER_LINK, "plant.uncertainty.armature_scale={uniform: [0.5, 1.5], per_link: true}",
                              "seed=3"])
    robot, drawn = load_robot(lp), draw(lp.profile.plant.uncertainty, 3, 6)
    nominal_inertia = load_profile("sim").profile.plant.uncertainty.inertia_scale
    for j in range(1, robot.nominal.njoints):
        nom, true = robot.nominal.inertias[j], robot.true.inertias[j]
        assert true.mass == pytest.approx(nom.mass * drawn["mass_scale"][j - 1], rel=1e-15)
        np.testing.assert_allclose(true.inertia, nom.inertia * nominal_inertia, rtol=1e-15)
        np.testing.assert_array_equal(true.lever, nom.lever)
    np.testing.assert_allclose(robot.true.armature, robot.nominal.armature * drawn["armature_scale"], rtol=1e-15)
    base = load_robot(load_profile("sim"))
    np.testing.assert_array_equal(robot.nominal.armature, base.nominal.armature)  # the nominal model is the URDF's
    assert all(robot.nominal.inertias[j] == base.nominal.inertias[j] for j in range(1, base.nominal.njoints))


def test_drawn_friction_and_disturbance_phase_reach_the_simulated_arm():
    sets = ["plant.uncertainty.viscous_scale={uniform: [0.5, 2.0], per_link: true}",
            "plant.uncertainty.disturbance_phase={uniform: [-3.14, 3.14], per_link: true}",
            "plant.noise_std=0", "seed=5"]
    lp = load_profile("sim", sets)
    drawn = draw(lp.profile.plant.uncertainty, 5, 6)
    robot = load_robot(lp)
    plant = make_plant(lp, robot, 1e-3)
    base = np.asarray(lp.profile.plant.friction.viscous, float)
    np.testing.assert_allclose(plant.viscous, base * drawn["viscous_scale"], rtol=1e-15)
    phase = drawn["disturbance_phase"]
    t = 0.37
    reference = Disturbance("paper", 6)(t)  # without phase
    shifted = Disturbance("paper", 6, phase=phase)(t)
    a = np.array([1.0, 0.4, 1.0, 0.2, 1.0, 0.4])
    w = np.array([1.0, np.pi, 1.0, 2 * np.pi, 1.0, 2 * np.pi])
    np.testing.assert_allclose(shifted - reference, a * (np.sin(w * t + phase) - np.sin(w * t)), atol=1e-15)
    # The compiled integrator evaluates the same shifted disturbance: one period against plain RK4.
    q, v = plant.q.copy(), plant.v.copy()
    tau = np.linspace(-2, 2, 6)
    plant.exchange(tau)
    for _ in range(lp.profile.plant.substeps):
        q, v = plain_rk4(plant.accel, 0.0, q, v, tau, 1e-3 / lp.profile.plant.substeps)
    np.testing.assert_allclose(plant.q, q, atol=1e-13)
    np.testing.assert_allclose(plant.v, v, atol=1e-11)


def test_a_runs_drawn_values_are_in_its_metadata(tmp_path):
    lp = load_profile("sim", [PER_LINK, f"log.dir={tmp_path}", "duration_s=0.02", "seed=11"])
    log = read_log(Experiment(lp, "e-e-nftsmc").run().log_path)
    assert json.loads(log.metadata["drawn"]) == draw(lp.profile.plant.uncertainty, 11, 6).values
    plain = load_profile("sim", [f"log.dir={tmp_path}", "duration_s=0.02"])
    assert json.loads(read_log(Experiment(plain, "nftsmc").run().log_path).metadata["drawn"]) == {}


@pytest.mark.parametrize("value, expected", [
    ("{uniform: [1.3, 1.2]}", "needs lo ≤ hi"),
    ("{normal: [1.0, 0.3]}", "a scale must stay in (0, 100]"),
    ("{uniform: [1, 2], normal: [1, 0.1]}", "give one of uniform"),
    ("{uniform: [1, 2], per_link: maybe}", "per_link"),
])
def test_a_bad_law_is_one_line_naming_the_key(tmp_path, value, expected):
    call = invoke("run", "--duration", "0.01", "--set", f"plant.uncertainty.mass_scale={value}", cwd=tmp_path)
    one_error_line(call, "plant.uncertainty.mass_scale", expected)


def _hilctl(*args, cwd: Path):
    """`hilctl ARGS` (a Monte Carlo sweep may take minutes), exit 0 without a traceback."""
    return ok(hilctl(*args, cwd=cwd, timeout=300))


MC = ["sweep", "-p", "paper", "-c", "nftsmc", "-c", "e-e-nftsmc", "--set", PER_LINK, "--seeds", "3",
      "--duration", "0.3", "--set", "transient_s=0.1", "--no-logs", "--out", "mc"]


def test_a_monte_carlo_sweep_tables_its_draws_resumes_and_reports_envelopes(tmp_path):
    _hilctl(*MC, cwd=tmp_path)
    folder = tmp_path / "mc"
    whole = (folder / "results.csv").read_bytes()
    with open(folder / "results.csv", encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    u = uncertainty(PER_LINK)
    names = drawn_names(u, 6)
    assert len(rows) == 6 and all(name in rows[0] for name in names)
    for r in rows:  # every strategy meets the same arm at a seed, the one the seed draws
        assert {k: float(r[k]) for k in names} == draw(u, int(r["seed"]), 6).values
    # Resume: the table cut mid-row, as a kill leaves it; the same command runs the rest, the same table.
    lines = whole.decode().splitlines(keepends=True)
    (folder / "results.csv").write_text("".join(lines[:3]) + lines[3][:30], encoding="utf-8")
    call = _hilctl(*MC, cwd=tmp_path)
    assert "6 points, 2 already finished" in call.out
    assert (folder / "results.csv").read_bytes() == whole
    # The envelopes: known answers from the table itself.
    report = _hilctl("report", "mc", "--json", "-", "--plot", "figs", cwd=tmp_path)
    env = json.loads(report.out)["robustness"]["mean_abs_e_after"]
    for e in env:
        values = [np.mean([float(r[f"mean_abs_e_after.j{j}"]) for j in range(1, 7)])
                  for r in rows if r["controller"] == e["controller"]]
        assert e["draws"] == 3 and e["worst"] == pytest.approx(max(values), rel=1e-12)
        assert e["median"] == pytest.approx(np.median(values), rel=1e-12)
        assert e["p5"] <= e["median"] <= e["p95"] <= e["worst"]
    assert (tmp_path / "figs" / "robustness-mean.png").stat().st_size > 10_000
    shown = _hilctl("report", "mc", cwd=tmp_path).out
    assert "robustness over 3 draws of the model" in shown
