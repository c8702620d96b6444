"""`hilctl sweep` and `hilctl report SWEEP_DIR`: expanding grids and samples into points, the metrics of
a point without a log against those of its log, identical tables from identical sweeps (whatever the
workers, the backend or the logging), resumption after an interruption, the Dask backend on a local
cluster, the summary over seeds, and bad input.

Points are short (0.1 s simulated, transient 0.05 s) and every folder is under tmp_path.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import cli_calls
import numpy as np
import pytest
import yaml
from cli_calls import ok, sole_error_line, start
from conftest import wait_until

from hilctl.errors import ProfileError
from hilctl.experiment import Experiment
from hilctl.log_reader import read_log
from hilctl.profile import load_profile
from hilctl.report import METRICS, OBSERVER_METRICS, analyse
from hilctl.sweep import MemoryLog
from hilctl.sweep_plan import plan
from hilctl.sweep_spec import SweepSpec, parse_distribution, parse_grid, parse_seeds, spec_from

SHORT = ["--duration", "0.1", "--set", "transient_s=0.05"]
# 2 strategies × 2 gains × 2 tracking-error limits × 2 seeds; the 5 mrad limit stops every run early.
BASE = ["-p", "paper", "-c", "nftsmc", "-c", "e-nftsmc", "--grid", "controller.reaching.k=5,10",
        "--grid", "safety.max_tracking_error=0.005,1.0", "--seeds", "2", *SHORT]
N_BASE = 16
ALL_METRICS = (*METRICS, *OBSERVER_METRICS)


def hilctl(*args, cwd: Path) -> cli_calls.Call:
    """cli_calls.hilctl, with the longer deadline a sweep may need."""
    return cli_calls.hilctl(*args, cwd=cwd, timeout=180)


@contextlib.contextmanager
def killed_on_failure(proc):
    """A sweep started in a session of its own: it and its workers are killed should the block fail."""
    try:
        yield
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise


def rows_written(results: Path) -> int:
    """Lines in a sweep's results.csv, its header included (0 before it exists)."""
    return len(results.read_text(encoding="utf-8").splitlines()) if results.exists() else 0


def table(folder: Path) -> list[dict[str, str]]:
    with open(folder / "results.csv", encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def timing_rows(folder: Path) -> int:
    return len((folder / "timing.csv").read_text(encoding="utf-8").splitlines()) - 1


def metrics_of(row: dict[str, str], metric: str) -> np.ndarray:
    return np.array([float(row[f"{metric}.j{j}"]) for j in range(1, 7)])


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """The base sweep with logs, run once for the module."""
    cwd = tmp_path_factory.mktemp("base")
    ok(hilctl("sweep", *BASE, "--out", "sweep", "-j", "2", cwd=cwd))
    return cwd / "sweep"


# --- grids, samples, seeds ----------------------------------------------------------------------------


def test_grid_values_are_yaml_lists():
    assert parse_grid("observer.eso.omega0=8,20,50") == ("observer.eso.omega0", [8, 20, 50])
    assert parse_grid("robot.armature=[1,1,1,0.1,0.1,0.1],0.2") == ("robot.armature", [[1, 1, 1, 0.1, 0.1, 0.1], 0.2])
    assert parse_grid("observer.kind=eso, kf-eso") == ("observer.kind", ["eso", "kf-eso"])


@pytest.mark.parametrize("text, expected", [
    ("observer.eso.omega0", "expected KEY=V1,V2"),
    ("=1,2", "expected KEY=V1,V2"),
    ("observer.eso.omega0=", "empty value list"),
    ("observer.eso.omega0=[1,2", "malformed value list"),
    ("observer.eso.omega0=1,,2", "malformed value list"),
])
def test_malformed_grids_name_the_option(text, expected):
    with pytest.raises(ProfileError) as info:
        parse_grid(text)
    assert str(info.value).startswith(f"--grid {text}: ") and expected in str(info.value)


def test_seeds_count_range_and_list():
    assert parse_seeds("3", "s") == [0, 1, 2]
    assert parse_seeds(3, "s") == [0, 1, 2]
    assert parse_seeds("5..8", "s") == [5, 6, 7, 8]
    assert parse_seeds("7,3,11", "s") == [7, 3, 11]
    assert parse_seeds([4, 2], "s") == [4, 2]
    for bad in ("0", "x", "3..1", "1,1", "-1,2", [1.5]):
        with pytest.raises(ProfileError, match="^s: "):
            parse_seeds(bad, "s")


def test_distributions_check_their_bounds():
    assert parse_distribution("loguniform:20:300", "r").kind == "loguniform"
    for bad in ("normal:0:1", "uniform:1", "uniform:2:1", "uniform:1:1", "loguniform:0:1", "int:1.5:3", "uniform:a:b"):
        with pytest.raises(ProfileError, match="^r: "):
            parse_distribution(bad, "r")


def spec(*grid: str, random: tuple[str, ...] = (), samples: int | None = None, sample_seed: int | None = None,
         seeds: str | None = None, controllers=None, profile="paper") -> SweepSpec:
    return spec_from(None, profile, ["duration_s=0.1"], list(grid), list(random), samples, sample_seed, seeds,
                     controllers, None)


def test_the_grid_is_the_product_of_its_axes_for_every_strategy_and_seed():
    sweep = plan(spec("controller.reaching.k=5,10,20", "observer.eso.omega0=8,30", seeds="3"))
    assert len(sweep.points) == 3 * 2 * 3 * 3  # values × values × the paper's 3 strategies × seeds
    assert sweep.params == ["controller.reaching.k", "observer.eso.omega0"]
    combos = {(p.controller, p.params["controller.reaching.k"], p.params["observer.eso.omega0"], p.seed)
              for p in sweep.points}
    assert len(combos) == len(sweep.points)
    first = sweep.points[0]
    assert (first.controller, first.seed, first.params) == (
        "nftsmc", 0, {"controller.reaching.k": 5.0, "observer.eso.omega0": 8.0})
    # Each point's profile is resolved: its one strategy, its seed, its values.
    for p in sweep.points:
        assert p.profile["controllers"] == [p.controller] and p.profile["seed"] == p.seed
        assert p.profile["controller"]["reaching"]["k"] == p.params["controller.reaching.k"]
        assert p.profile["duration_s"] == 0.1


def test_point_identity_is_stable_and_follows_what_decides_the_numbers():
    a = plan(spec("controller.reaching.k=5,10", seeds="2"))
    b = plan(spec("controller.reaching.k=5,10", seeds="2"))
    assert [p.id for p in a.points] == [p.id for p in b.points] and a.id == b.id
    c = plan(spec("controller.reaching.k=5,11", seeds="2"))
    assert len({p.id for p in a.points} & {p.id for p in c.points}) == len(a.points) // 2
    assert a.id != c.id
    # The same points given in another order are the same sweep.
    d = plan(spec("controller.reaching.k=10,5", seeds="1,0"))
    assert {p.id for p in d.points} == {p.id for p in a.points} and d.id == a.id


def test_random_samples_are_reproducible_and_within_their_ranges():
    random = ("controller.reaching.k=uniform:5:20", "observer.kalman.omega0=loguniform:20:300",
              "plant.substeps=int:1:3")
    a = plan(spec(random=random, samples=6, sample_seed=4, controllers=["e-e-nftsmc"]))
    b = plan(spec(random=random, samples=6, sample_seed=4, controllers=["e-e-nftsmc"]))
    c = plan(spec(random=random, samples=6, sample_seed=5, controllers=["e-e-nftsmc"]))
    assert len(a.points) == 6
    assert [p.params for p in a.points] == [p.params for p in b.points]
    assert [p.params for p in a.points] != [p.params for p in c.points]
    for p in a.points:
        k, omega, sub = (p.params[key] for key in ("controller.reaching.k", "observer.kalman.omega0", "plant.substeps"))
        assert 5 <= k <= 20 and 20 <= omega <= 300 and sub in (1, 2, 3)
        assert float(f"{k:.6g}") == k  # rounded to 6 significant digits: exact in the point's YAML
    # With a grid, every grid value meets every sample.
    g = plan(spec("controller.reaching.eta=0.3,0.6", random=random[:1], samples=4, controllers=["e-nftsmc"]))
    assert len(g.points) == 8
    assert {p.params["controller.reaching.k"] for p in g.points[:4]} == {p.params["controller.reaching.k"]
                                                                         for p in g.points[4:]}


@pytest.mark.parametrize("grid, expected", [
    ("observer.omega0=8,20,50", "--grid observer.omega0=8,20,50: unknown key observer.omega0 (known there: kind, eso"),
    ("rate_hz.x=1,2", "rate_hz is a value, not a section"),
    ("seed=1,2", "seed cannot be swept; use --seeds"),
    ("log.dir=a,b", "log.dir cannot be swept"),
    ("plant.kind=sim,can", "plant.kind cannot be swept"),
    ("observer.eso.omega0=8,-1", "--grid observer.eso.omega0=8,-1: value -1: Input should be greater than 0"),
    ("robot.armature=[1,2]", "--grid robot.armature=[1,2]: value [1, 2]: 2 values, the robot has 6 joints"),
    ("observer.eso.omega0=8,8.0", "two points of the sweep are the same run"),
])
def test_bad_grids_are_found_before_anything_runs(grid, expected):
    with pytest.raises(ProfileError) as info:
        plan(spec(grid))
    assert expected in str(info.value) and "\n" not in str(info.value)


def test_a_sweep_file_is_the_same_sweep_as_its_options(tmp_path):
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump({
        "profile": "paper", "controllers": ["e-nftsmc"], "seeds": "1..3", "set": {"duration_s": 0.1},
        "grid": {"controller.reaching.k": [5, 10]},
        "random": {"samples": 2, "seed": 1, "params": {"observer.eso.omega0": "uniform:5:40"}}}), encoding="utf-8")
    from_file = plan(spec_from(path, None, [], [], [], None, None, None, None, None))
    from_options = plan(spec("controller.reaching.k=5,10", random=("observer.eso.omega0=uniform:5:40",), samples=2,
                             sample_seed=1, seeds="1..3", controllers=["e-nftsmc"]))
    assert from_file.id == from_options.id and len(from_file.points) == 2 * 2 * 3
    # Options add to the file: another axis is another sweep.
    wider = plan(spec_from(path, None, [], ["controller.reaching.eta=0.4,0.5"], [], None, None, None, None, None))
    assert len(wider.points) == 2 * len(from_file.points)


def test_a_can_profile_is_never_swept():
    with pytest.raises(ProfileError, match="sweeps run simulated profiles only"):
        plan(spec("controller.reaching.k=5,10", profile="canbus"))


# --- metrics without a log are the metrics of the log --------------------------------------------------


def test_metrics_from_memory_equal_those_of_the_written_log(tmp_path):
    lp = load_profile("paper", ["duration_s=0.3", "transient_s=0.1", "seed=3"])
    logged = Experiment(lp, "e-e-nftsmc").run(log_path=tmp_path / "point.mcap")
    in_memory = Experiment(lp, "e-e-nftsmc").run(log_path=tmp_path / "point.mcap", log_type=MemoryLog)
    assert isinstance(in_memory.log, MemoryLog) and len(list(tmp_path.iterdir())) == 1
    from_file, from_memory = read_log(tmp_path / "point.mcap"), in_memory.log.data()
    assert from_file.metadata.keys() == from_memory.metadata.keys()
    assert np.array_equal(from_file.k, from_memory.k) and np.array_equal(from_file.t, from_memory.t)
    assert from_file.fields.keys() == from_memory.fields.keys()
    for name in from_file.fields:
        assert np.array_equal(from_file.fields[name], from_memory.fields[name]), name
    assert [e["kind"] for e in from_file.events] == [e["kind"] for e in from_memory.events] == ["start", "stop"]
    a, b = analyse(from_file), analyse(from_memory)
    for group in ("metrics", "observer"):
        for name, values in getattr(a, group).items():
            assert np.array_equal(values, getattr(b, group)[name], equal_nan=True), name
    assert logged.summary.rms_e.tolist() == in_memory.summary.rms_e.tolist()


# --- the command ------------------------------------------------------------------------------------


def test_a_sweep_writes_one_row_per_point_its_profiles_and_logs(base):
    rows = table(base)
    assert len(rows) == N_BASE
    header = list(rows[0])
    assert header[:8] == ["point", "controller", "observer", "seed", "controller.reaching.k",
                          "safety.max_tracking_error", "outcome", "cycles"]
    assert header[8:] == ["simulated_s", *(f"{m}.j{j}" for m in ALL_METRICS for j in range(1, 7))]
    # Sorted in the sweep's own order: strategy, then each axis, then seed.
    keys = [(r["controller"], float(r["controller.reaching.k"]), float(r["safety.max_tracking_error"]),
             int(r["seed"])) for r in rows]
    assert keys == sorted(keys, key=lambda k: (["nftsmc", "e-nftsmc"].index(k[0]), *k[1:]))
    assert {r["observer"] for r in rows} == {"none", "eso"}
    for r in rows:
        faulted = float(r["safety.max_tracking_error"]) == 0.005
        assert (r["outcome"] == "completed") != faulted
        assert ("tracking error" in r["outcome"]) == faulted
        assert int(r["cycles"]) == (100 if not faulted else int(r["cycles"])) and int(r["cycles"]) > 0
        assert (base / "points" / f"{r['point']}.yaml").is_file()
        assert (base / "logs" / f"{r['point']}.mcap").is_file()
    assert timing_rows(base) == N_BASE
    manifest = yaml.safe_load((base / "sweep.yaml").read_text(encoding="utf-8"))
    assert manifest["points"] == N_BASE and manifest["seeds"] == [0, 1] and manifest["logs"] is True


def test_a_points_log_and_its_profile_give_its_row(base, tmp_path):
    """The row is the report of the point's log, and the point's YAML reruns it to the same numbers."""
    row = next(r for r in table(base) if r["outcome"] == "completed" and r["controller"] == "e-nftsmc")
    ok(hilctl("report", base / "logs" / f"{row['point']}.mcap", "--json", tmp_path / "log.json", cwd=tmp_path))
    ok(hilctl("run", "--profile", base / "points" / f"{row['point']}.yaml", "--set", f"log.dir={tmp_path / 'rerun'}",
              cwd=tmp_path))
    (rerun,) = (tmp_path / "rerun").glob("*.mcap")
    ok(hilctl("report", rerun, "--json", tmp_path / "rerun.json", cwd=tmp_path))
    for name in ("log.json", "rerun.json"):
        report = json.loads((tmp_path / name).read_text(encoding="utf-8"))
        assert report["config"]["seed"] == row["seed"] and report["config"]["controller"] == "e-nftsmc"
        for m in METRICS:
            assert report["metrics"][m] == [None if np.isnan(x) else x for x in metrics_of(row, m)], (name, m)
        for m in OBSERVER_METRICS:
            assert report["observer"][m] == metrics_of(row, m).tolist(), (name, m)


def test_identical_sweeps_give_identical_tables(base, tmp_path):
    """Metrics only, one worker, and the Dask backend on a local cluster: the same table, byte for byte."""
    ok(hilctl("sweep", *BASE, "--no-logs", "-j", "1", "--out", "memory", cwd=tmp_path))
    ok(hilctl("sweep", *BASE, "--no-logs", "--backend", "dask", "-j", "2", "--out", "dask", cwd=tmp_path))
    expected = (base / "results.csv").read_bytes()
    assert (tmp_path / "memory" / "results.csv").read_bytes() == expected
    assert (tmp_path / "dask" / "results.csv").read_bytes() == expected
    assert not (tmp_path / "memory" / "logs").exists()


def test_the_dask_backend_runs_on_an_existing_scheduler(base, tmp_path):
    """--address: a scheduler that is already up (here a local one, its worker a thread of this process)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, processes=False, protocol="tcp", dashboard_address=None) as cluster:
        call = ok(hilctl("sweep", *BASE, "--no-logs", "--backend", "dask", "--address", cluster.scheduler_address,
                         "--out", "remote", cwd=tmp_path))
    assert f"Dask scheduler at {cluster.scheduler_address}" in call.out
    assert (tmp_path / "remote" / "results.csv").read_bytes() == (base / "results.csv").read_bytes()
    workers = {line.rsplit(",", 1)[1] for line in (tmp_path / "remote" / "timing.csv").read_text().splitlines()[1:]}
    assert workers == {f"{os.uname().nodename}:{os.getpid()}"}  # every point ran in this process's worker


def test_running_the_same_sweep_again_runs_only_what_is_missing(base, tmp_path):
    """A table cut after five rows, mid-line, as a kill would leave it: the five are kept, the rest run."""
    folder = tmp_path / "sweep"
    shutil.copytree(base, folder)
    lines = (folder / "results.csv").read_text(encoding="utf-8").splitlines(keepends=True)
    (folder / "results.csv").write_text("".join(lines[:6]) + lines[6][:40], encoding="utf-8")
    before = timing_rows(folder)
    call = ok(hilctl("sweep", *BASE, "--out", folder, cwd=tmp_path))
    assert f"{N_BASE} points, 5 already finished" in call.out
    assert timing_rows(folder) == before + N_BASE - 5
    assert (folder / "results.csv").read_bytes() == (base / "results.csv").read_bytes()
    # Again: nothing left to run.
    call = ok(hilctl("sweep", *BASE, "--out", folder, cwd=tmp_path))
    assert f"{N_BASE} already finished" in call.out and timing_rows(folder) == before + N_BASE - 5


def test_an_interrupted_sweep_keeps_its_finished_points_and_resumes(tmp_path):
    """Ctrl-C (SIGINT to the process group) while points run: exit 130, the finished rows kept, the
    interrupted points' logs closed with the reason; the same command finishes the sweep, and the table
    is the one an uninterrupted sweep gives."""
    args = ["sweep", "-p", "sim", "--seeds", "8", "--duration", "0.4", "--set", "transient_s=0.1", "-j", "2"]
    proc = start(*args, "--out", "sweep", cwd=tmp_path, start_new_session=True)
    results = tmp_path / "sweep" / "results.csv"
    # Two rows written (or the sweep over, which the assertions below then report)
    with killed_on_failure(proc):
        wait_until(lambda: proc.poll() is not None or rows_written(results) >= 3, 120, what="two rows in the table")
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "run the same command again to resume" in err
    kept = table(tmp_path / "sweep")
    assert 2 <= len(kept) < 8 and all(r["outcome"] == "completed" for r in kept)
    for log in (tmp_path / "sweep" / "logs").glob("*.mcap"):
        data = read_log(log)
        stop = [e for e in data.events if e["kind"] == "stop"]
        assert data.complete and len(stop) == 1
        assert stop[0]["reason"] == "completed" or "interrupted" in stop[0]["reason"]
    call = ok(hilctl(*args, "--out", "sweep", cwd=tmp_path))
    assert f"8 points, {len(kept)} already finished" in call.out
    ok(hilctl(*args, "--no-logs", "--out", "straight", cwd=tmp_path))
    assert results.read_bytes() == (tmp_path / "straight" / "results.csv").read_bytes()


def _workers_of(pid: int) -> list[int]:
    """The sweep's local worker processes (multiprocessing's spawned children of `pid`)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid and b"spawn_main" in (stat.parent / "cmdline").read_bytes():
                found.append(int(stat.parent.name))
    return found


def test_ctrl_c_while_the_workers_start_is_told_once_and_leaves_none_behind(tmp_path):
    """The local workers start while the sweep is planned, so a Ctrl-C then reaches them as they import:
    only the sweep's own process says so, and none of them is left running."""
    args = ["sweep", "-p", "sim", "--seeds", "4", "--duration", "0.4", "--no-logs", "-j", "2", "--out", "sweep"]
    proc = start(*args, cwd=tmp_path, start_new_session=True)
    with killed_on_failure(proc):
        wait_until(lambda: proc.poll() is not None or _workers_of(proc.pid), 120, interval=0.01,
                   what="a worker process")
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.count("interrupted") == 1, err
    _assert_gone(proc, "workers of a sweep interrupted as they started")


def test_a_sweep_whose_planning_fails_ends_the_workers_started_beside_it(tmp_path):
    proc = start("sweep", "-p", "sim", "--grid", "no_such_key=1,2", "--no-logs", "-j", "2", cwd=tmp_path,
                 start_new_session=True)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and "no_such_key" in err and "Traceback" not in err, err
    _assert_gone(proc, "workers of a sweep that failed to plan")


def _assert_gone(proc, what: str) -> None:
    """Nothing left in the ended sweep's process group (its workers' too) within 60 s."""

    def gone() -> bool:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return True
        return False

    try:
        wait_until(gone, 60, interval=0.1)
    except AssertionError:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"{what} are still running after 60 s")


def test_ctrl_c_while_a_row_is_written_records_it_once(tmp_path, monkeypatch):
    """SIGINT landing just after a finished point's row reached the table: the interrupted sweep's last
    look at its finished points must not write that row a second time."""
    import hilctl.sweep as sweep_module
    from hilctl.sweep import run_sweep
    from hilctl.sweep_folder import TABLE, open_folder

    class InterruptedAtFirstFlush:
        def __init__(self, f):
            self.f, self.sent = f, False

        def __getattr__(self, name):
            return getattr(self.f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def flush(self):
            self.f.flush()
            if not self.sent:
                self.sent = True
                os.kill(os.getpid(), signal.SIGINT)

    def opened(path, *args, **kwargs):
        f = open(path, *args, **kwargs)
        return InterruptedAtFirstFlush(f) if Path(path).name == TABLE else f

    sweep = plan(spec(seeds="3", controllers=["nftsmc"]))
    folder = open_folder(sweep, tmp_path / "sweep", no_logs=True)
    monkeypatch.setattr(sweep_module, "open", opened, raising=False)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(sweep, folder, no_logs=True, workers=1)
    folder.lock.close()
    ids = [r["point"] for r in table(tmp_path / "sweep")]
    assert len(ids) >= 1 and len(ids) == len(set(ids)), ids
    assert timing_rows(tmp_path / "sweep") == len(ids)


def test_a_killed_sweep_leaves_no_workers_behind_and_resumes(tmp_path):
    """SIGKILL to the sweep's own process: its workers end by themselves, the rows written stay, and the
    same command runs the rest."""
    args = ["sweep", "-p", "sim", "--seeds", "12", "--duration", "0.4", "--no-logs", "-j", "2", "--out", "sweep"]
    proc = start(*args, cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results = tmp_path / "sweep" / "results.csv"
    # One row written (or the sweep over, which the assertions below then report)
    with killed_on_failure(proc):
        wait_until(lambda: proc.poll() is not None or rows_written(results) >= 2, 120, what="a row in the table")
    proc.kill()
    proc.wait(timeout=30)
    _assert_gone(proc, "the workers of a killed sweep")  # they are in its process group until they end
    kept = len(table(tmp_path / "sweep"))
    assert 1 <= kept < 12
    call = ok(hilctl(*args, cwd=tmp_path))
    assert f"12 points, {kept} already finished" in call.out and len(table(tmp_path / "sweep")) == 12


# --- the summary ------------------------------------------------------------------------------------


def test_report_of_a_sweep_summarises_each_group_over_its_seeds(base, tmp_path):
    call = ok(hilctl("report", base, "--json", tmp_path / "s.json", "--plot", tmp_path / "figs", cwd=tmp_path))
    summary = json.loads((tmp_path / "s.json").read_text(encoding="utf-8"))
    assert summary["metric"] == "mean_abs_e_after" and summary["joint"] == "mean"
    assert summary["finished"] == N_BASE and len(summary["groups"]) == 8
    rows = table(base)
    for g in summary["groups"]:
        mine = [r for r in rows if r["controller"] == g["controller"]
                and float(r["controller.reaching.k"]) == g["params"]["controller.reaching.k"]
                and float(r["safety.max_tracking_error"]) == g["params"]["safety.max_tracking_error"]]
        assert g["seeds"] == len(mine) == 2
        done = [metrics_of(r, "mean_abs_e_after").mean() for r in mine if r["outcome"] == "completed"]
        assert g["faults"] == 2 - len(done) and g["completed"] == len(done)
        if done:
            assert g["mean"] == pytest.approx(np.mean(done), rel=1e-12)
            assert g["std"] == pytest.approx(np.std(done, ddof=1), rel=1e-9)
            assert g["worst"] == max(done)
            assert g["worst_seed"] == int(mine[int(np.argmax(done))]["seed"])
        else:
            assert g["mean"] is None and g["worst"] is None
    clean = [g for g in summary["groups"] if g["faults"] == 0]
    assert len(clean) == 4
    assert summary["best"] == min(clean, key=lambda g: g["mean"])
    assert "best point: " + summary["best"]["controller"] in call.out.replace("\n", " ")
    figures = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert figures == ["sweep-mean_abs_e_after-box.png", "sweep-mean_abs_e_after-vs-controller.reaching.k.png",
                       "sweep-mean_abs_e_after-vs-safety.max_tracking_error.png"]
    for name in figures:
        assert (tmp_path / "figs" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_report_of_a_sweep_takes_a_metric_and_a_joint(base, tmp_path):
    call = ok(hilctl("report", base, "--metric", "rms_tau", "--joint", "2", "--json", "-", cwd=tmp_path))
    summary = json.loads(call.out)
    assert summary["metric"] == "rms_tau" and summary["joint"] == "shoulder_lift_joint"
    rows = [r for r in table(base) if r["controller"] == "nftsmc" and r["outcome"] == "completed"
            and float(r["controller.reaching.k"]) == 5]
    group = next(g for g in summary["groups"] if g["controller"] == "nftsmc" and g["faults"] == 0
                 and g["params"]["controller.reaching.k"] == 5)
    assert group["worst"] == max(float(r["rms_tau.j2"]) for r in rows)


def test_runs_shorter_than_the_transient_say_why_no_point_is_best(tmp_path):
    """Every point completes, but ends before transient_s: the ranking metric, taken after the transient,
    has no samples. The summary says so, not that a fault or a missing run is to blame, and names the
    whole-run metric that does rank the points."""
    call = ok(hilctl("sweep", "-p", "sim", "--grid", "controller.reaching.k=5,10", "--duration", "0.05",
                     "--set", "transient_s=0.1", "--no-logs", "-j", "1", "--out", "short", cwd=tmp_path))
    assert {r["outcome"] for r in table(tmp_path / "short")} == {"completed"}
    why = ("best point: none (every run ended by 0.05 s, before its transient_s of 0.1 s: mean_abs_e_after, "
           "measured after the transient, is undefined; rank on the whole run with `hilctl report short --metric "
           "mean_abs_e`, or sweep runs longer than transient_s)")
    for out in (call.out, ok(hilctl("report", "short", cwd=tmp_path)).out):
        assert why in " ".join(out.split()), out
        assert "has a fault" not in out
    ranked = ok(hilctl("report", "short", "--metric", "mean_abs_e", cwd=tmp_path)).out
    assert "best point: e-e-nftsmc at controller.reaching.k=" in ranked, ranked


def test_a_grid_over_transient_s_names_the_range_of_transients_no_run_reached(tmp_path):
    ok(hilctl("sweep", "-p", "sim", "--grid", "transient_s=0.1,0.2", "--duration", "0.05", "--no-logs", "-j", "1",
              "--out", "short", cwd=tmp_path))
    out = " ".join(ok(hilctl("report", "short", cwd=tmp_path)).out.split())
    assert "every run ended by 0.05 s, before its transient_s of 0.1–0.2 s" in out, out


# --- bad input --------------------------------------------------------------------------------------


@pytest.mark.parametrize("args, expected", [
    (["--grid", "observer.omega0=8,20,50"], "--grid observer.omega0=8,20,50: unknown key observer.omega0"),
    (["--grid", "observer.eso.omega0=[8,20"], "--grid observer.eso.omega0=[8,20: malformed value list"),
    (["--grid", "observer.eso.omega0="], "--grid observer.eso.omega0=: empty value list"),
    (["--grid", "observer.eso.omega0=8,-1"], "value -1: Input should be greater than 0"),
    (["--random", "controller.reaching.k=normal:1:2"], "--random controller.reaching.k=normal:1:2: expected uniform"),
    (["--seeds", "3..1"], "--seeds 3..1: "),
    (["-c", "nope"], "'nope' is not one of 'nftsmc', 'e-nftsmc', 'e-e-nftsmc', 'ctc-pd'"),
    (["--backend", "spark"], "'spark' is not one of 'local', 'dask'"),
    (["-p", "canbus"], "sweeps run simulated profiles only"),
    (["--out", "OTHER"], "holds another sweep"),
    (["FILE"], "sweep.yaml: grid.observer.eso.omega0: empty value list"),
], ids=["unknown-key", "malformed", "empty", "bad-value", "bad-random", "bad-seeds", "bad-controller",
        "bad-backend", "can-profile", "other-sweep", "sweep-file"])
def test_bad_input_is_one_error_line_and_exit_2(base, tmp_path, args, expected):
    (tmp_path / "sweep.yaml").write_text("grid:\n  observer.eso.omega0: []\n", encoding="utf-8")
    args = [str(base) if a == "OTHER" else str(tmp_path / "sweep.yaml") if a == "FILE" else a for a in args]
    before = sorted(p.name for p in base.rglob("*"))
    call = hilctl("sweep", *args, *SHORT, cwd=tmp_path)
    assert call.code == 2, f"exit {call.code}\nstdout:\n{call.out}\nstderr:\n{call.err}"
    sole_error_line(call, expected)
    assert not (tmp_path / "logs").exists()
    assert sorted(p.name for p in base.rglob("*")) == before


@pytest.mark.parametrize("args, expected", [
    (["--metric", "nope"], "--metric nope: unknown"),
    (["--joint", "9"], "--joint 9: expected mean, max, a joint number 1–6"),
    (["--transient", "1"], "--transient applies to a log"),
])
def test_bad_report_options_on_a_sweep(base, tmp_path, args, expected):
    call = hilctl("report", base, *args, cwd=tmp_path)
    assert call.code == 2 and "Traceback" not in call.err
    assert expected in call.err and len(call.err.splitlines()) == 1, call.err


def test_a_point_run_before_the_stretches_are_cached_gives_the_same_row(monkeypatch):
    """A first sweep's local workers run their points in the loop's Python until the helper has cached the
    compiled stretches, then in them: a point's results must not depend on which (rows are written with
    repr, so equal means byte for byte in results.csv)."""
    import hilctl.sweep as sweep_module
    from hilctl.sweep_plan import Task

    sweep = plan(SweepSpec(profile="sim", sets=["transient_s=0.1"], grid={}, seeds=[3], duration_s=0.3))
    point = sweep.points[0]
    built = []
    real_init = Experiment.__init__

    def recording(self, *args, **kwargs):
        built.append(kwargs.get("compiled_cycles", True))
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(Experiment, "__init__", recording)
    stretched = sweep_module.run_point(Task(point, None, cached_stretches_only=True))
    monkeypatch.setattr(sweep_module, "stretches_cached", lambda: False)
    in_python = sweep_module.run_point(Task(point, None, cached_stretches_only=True))
    assert built == [True, False]
    assert stretched.outcome == in_python.outcome == "completed"
    assert stretched.row(point, len(sweep.joints), sweep.draws) == in_python.row(point, len(sweep.joints), sweep.draws)
