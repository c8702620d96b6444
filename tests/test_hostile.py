"""Issue 13: hostile input, concurrency and interrupts. One test per item, named after it; the fuzzers
are in tests/test_fuzz.py. Most calls are in-process (tests/cli_calls.py), a few are real programs."""

from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from cli_calls import check_contract, interpreter_start_s, invoke, logs_in, one_error_line, start
from cli_calls import hilctl as program

import hilctl.experiment
import hilctl.log
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.errors import HilctlError
from hilctl.log import LogExists, RunLog
from hilctl.log_reader import read_log

MODELS = Path(__file__).parents[1] / "hilctl" / "models"
FAST = ("run", "-p", "sim", "--duration", "0.02")
N = 6


@pytest.fixture
def frozen_clock(monkeypatch):
    """Every run starts in the same second."""
    class Frozen(datetime):
        @classmethod
        def now(cls, tz=None):
            return datetime(2026, 12, 13, 21, 48, 9, tzinfo=timezone.utc)

    monkeypatch.setattr(hilctl.experiment, "datetime", Frozen)
    return "20261213-214809"


def noise(k, n_fields):
    """Values that do not compress: a chunk holds about a thousand cycles, as in a real run."""
    return np.random.default_rng(k).normal(size=(n_fields, N))


def write_log(path: Path, cycles: int = 50, values=None, events=()) -> Path:
    fields = CYCLE_FIELDS + TRUTH_FIELDS
    log = RunLog(path, N, True, {"controller": "nftsmc", "joint_names": ",".join(f"j{i}" for i in range(N))})
    log.event(0.0, "start", "run started")
    for k in range(cycles):
        row = np.full((len(fields), N), 1e-3 * k) if values is None else values(k, len(fields))
        log.write_cycle(k, k * 1e-3, row)
    for e in events:
        log.event(*e)
    log.event(cycles * 1e-3, "stop", "completed")
    log.close()
    return path


# --- 1. and 6.: log files --------------------------------------------------------------------------


def test_two_runs_in_the_same_second_write_two_logs(tmp_path, frozen_clock):
    for _ in range(2):
        check_contract(call := invoke(*FAST, cwd=tmp_path))
        assert call.code == 0
    paths = logs_in(tmp_path / "logs")
    assert [p.name for p in paths] == [f"{frozen_clock}-sim-e-e-nftsmc-2.mcap", f"{frozen_clock}-sim-e-e-nftsmc.mcap"]
    assert all(read_log(p).complete and len(read_log(p).k) == 20 for p in paths)


def test_a_log_is_created_exclusively_and_a_race_takes_the_next_name(tmp_path, frozen_clock, monkeypatch):
    """The name picked is free when it is picked, and taken when the log is created (another run won the
    race): this run takes the next name instead of writing over the other's log."""
    taken = tmp_path / "logs" / f"{frozen_clock}-sim-e-e-nftsmc.mcap"
    real = hilctl.experiment.log_path_for
    calls = []

    def racing(*args):
        path = real(*args)
        if not calls:
            path.parent.mkdir(exist_ok=True)
            path.write_bytes(b"the other run's log")
        calls.append(path)
        return path

    monkeypatch.setattr(hilctl.experiment, "log_path_for", racing)
    check_contract(call := invoke(*FAST, cwd=tmp_path))
    assert call.code == 0 and taken.read_bytes() == b"the other run's log"
    assert read_log(taken.with_name(f"{frozen_clock}-sim-e-e-nftsmc-2.mcap")).complete
    with pytest.raises(LogExists):
        RunLog(taken, N, False, {})


def test_a_planted_symlink_in_the_log_folder_is_never_written_through(tmp_path, frozen_clock):
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    (tmp_path / "logs").mkdir()
    planted = tmp_path / "logs" / f"{frozen_clock}-sim-e-e-nftsmc.mcap"
    planted.symlink_to(victim)
    dangling = tmp_path / "logs" / f"{frozen_clock}-sim-e-e-nftsmc-2.mcap"
    dangling.symlink_to(tmp_path / "nowhere")
    check_contract(call := invoke(*FAST, cwd=tmp_path))
    assert call.code == 0
    assert victim.read_bytes() == b"precious" and not (tmp_path / "nowhere").exists()
    assert read_log(tmp_path / "logs" / f"{frozen_clock}-sim-e-e-nftsmc-3.mcap").complete
    with pytest.raises(LogExists):
        RunLog(planted, N, False, {})


# --- 2.: a sweep folder is locked -----------------------------------------------------------------


def test_a_second_sweep_on_a_locked_folder_is_refused(tmp_path):
    from hilctl.sweep_folder import open_folder
    from hilctl.sweep_plan import plan
    from hilctl.sweep_spec import spec_from

    spec = spec_from(None, "sim", [], [], [], None, None, "2", None, 0.02)
    first = open_folder(plan(spec), tmp_path / "sweep", True)
    call = invoke("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--out", "sweep", cwd=tmp_path)
    one_error_line(call, "sweep", "another sweep is running in this folder", f"process {os.getpid()}")
    first.lock.close()  # released: the sweep runs
    call = invoke("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--no-logs", "-j", "1", "--out",
                  "sweep", cwd=tmp_path)
    check_contract(call)
    assert call.code == 0 and "2 points run" in call.out


def test_a_sweep_folder_being_created_by_another_sweep_is_named_as_such(tmp_path):
    """The moment between another sweep's lock and its manifest: its folder holds the lock and points/ only.
    A sweep started then is told that another sweep runs there, not that the folder is foreign."""
    from hilctl.sweep_folder import LOCK, POINTS, lock_folder

    folder = tmp_path / "sweep"
    (folder / POINTS).mkdir(parents=True)
    held = lock_folder(folder)
    call = invoke("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--out", "sweep", cwd=tmp_path)
    one_error_line(call, "sweep", "another sweep is running in this folder", f"process {os.getpid()}")
    held.close()
    assert sorted(p.name for p in folder.iterdir()) == sorted([LOCK, POINTS])  # nothing written while refused
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("not a sweep")
    call = invoke("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--out", "mine", cwd=tmp_path)
    one_error_line(call, "sweep", "mine exists and is not a sweep folder")
    assert not (tmp_path / "mine" / LOCK).exists()


# --- 3.: every float finite and in range, before the bus is opened --------------------------------

BAD_FLOATS = ["trajectory.omega=.nan", "trajectory.amplitude=.inf", "plant.q0=.nan", "disturbance.scale=.nan",
              "disturbance.values=1e308", "transient_s=.inf", "observer.kalman.omega0=1e200",
              "trajectory.offset=[0,0,-.inf,0,0,0]", "safety.torque_limit=.nan", "emulator.faults.silent={1: .nan}",
              "robot.armature=-.inf", "controller.reaching.k=1e300", "plant.uncertainty.mass_scale=.nan"]


@pytest.mark.parametrize("setting", BAD_FLOATS)
def test_non_finite_and_huge_floats_are_refused_before_the_bus_is_opened(tmp_path, monkeypatch, setting):
    def no_bus(*args, **kwargs):
        raise AssertionError("the bus was opened for a profile that is not valid")

    monkeypatch.setattr(hilctl.experiment, "CanSession", no_bus)
    for args in (FAST, ("run", "-p", "canbus", "--emulate", "--yes", "--duration", "0.02")):
        call = invoke(*args, "--set", setting, cwd=tmp_path)
        one_error_line(call, f"--set {setting}")
    assert not (tmp_path / "logs").exists()


def test_report_json_never_writes_infinity_or_nan(tmp_path):
    def values(k, n_fields):
        row = np.full((n_fields, N), 1e-3)
        row[CYCLE_FIELDS.index("tau_applied")] = [np.inf, -np.inf, np.nan, 1.0, 1.0, 1.0]
        row[CYCLE_FIELDS.index("e")] = np.nan
        return row

    path = write_log(tmp_path / "inf.mcap", values=values, events=[(float("inf"), "info", "odd time")])
    call = invoke("report", str(path), "--json", "-", cwd=tmp_path)
    check_contract(call)

    def refuse(name):
        raise AssertionError(f"{name} in the JSON")

    data = json.loads(call.out, parse_constant=refuse)
    assert data["metrics"]["peak_tau"][:3] == [None, None, None]
    call = invoke("report", str(path), "--json", "out.json", cwd=tmp_path)
    json.loads((tmp_path / "out.json").read_text(), parse_constant=refuse)


# --- 4.: Ctrl-C at any moment ----------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallowed interrupt
def test_a_ctrl_c_swallowed_while_the_kernels_load_still_exits_130(tmp_path, monkeypatch):
    """Python swallows a KeyboardInterrupt raised inside a finaliser ("Exception ignored …"), which is
    where a Ctrl-C can land while Numba loads the kernels: the run must not go on as if nothing happened."""
    real = hilctl.experiment.compile_kernels

    class Finaliser:
        def __del__(self):
            signal.raise_signal(signal.SIGINT)

    def interrupted_while_loading(*args):
        Finaliser()  # collected at once: the interrupt is raised in __del__ and swallowed
        real(*args)

    monkeypatch.setattr(hilctl.experiment, "compile_kernels", interrupted_while_loading)
    call = invoke(*FAST, cwd=tmp_path)
    assert call.code == 130 and call.err_lines[-1] == "hilctl: interrupted", call
    assert not (tmp_path / "logs").exists() or not logs_in(tmp_path / "logs")


def test_a_ctrl_c_while_the_log_is_created_leaves_a_whole_log(tmp_path, monkeypatch):
    """Between a log's creation and the run's start a Ctrl-C (or a sweep's SIGTERM to its workers) left a
    file with a header only: now the log is finished, with a stop event saying so."""
    class InterruptedLog(RunLog):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(hilctl.experiment, "RunLog", InterruptedLog)
    monkeypatch.setattr(hilctl.experiment.Experiment.run, "__defaults__", (None, None, InterruptedLog))
    call = invoke(*FAST, cwd=tmp_path)
    assert call.code == 130 and call.err_lines == ["hilctl: interrupted"], call
    (path,) = logs_in(tmp_path / "logs")
    log = read_log(path)
    assert log.complete and len(log.k) == 0
    assert [(e["kind"], e["reason"]) for e in log.events] == [("stop", "interrupted (SIGINT) before the run started")]


def test_importing_hilctl_from_another_program_leaves_its_ctrl_c_alone():
    """Only the program itself (`hilctl`, `python -m hilctl`) takes Ctrl-C over while it starts; another
    `python -m` program that imports hilctl (pytest, a user's tool) keeps Python's KeyboardInterrupt."""
    # The program's Ctrl-C is Python's to begin with, whatever this one inherited (a job started in the
    # background of a shell inherits SIGINT ignored).
    code = ("import signal, sys; sys.argv[0] = sys.argv[1]; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "import hilctl.cli; print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)")
    for argv0, kept in (("/x/site-packages/pytest/__main__.py", True), ("/x/bin/mytool", True),
                        ("/x/site-packages/hilctl/__main__.py", False), ("/x/bin/hilctl", False)):
        proc = subprocess.run([sys.executable, "-c", code, argv0], capture_output=True, text=True, timeout=60)
        assert proc.stdout.strip() == str(kept), (argv0, proc.stdout, proc.stderr)


def test_a_ctrl_c_in_the_first_tenths_of_a_second_exits_130_with_one_line(tmp_path):
    """While the modules load (before main()) and while the command starts: one line, 130, never a
    traceback or death by the signal. Delays count from the end of the interpreter's own start-up, which
    is before any hilctl code runs (measured here, so a slow machine shifts them)."""
    base = interpreter_start_s()
    for delay in (0.02, 0.1, 0.25):
        proc = start(*FAST, cwd=tmp_path)
        time.sleep(base * 1.5 + delay)  # kept on purpose: the moment of the Ctrl-C is the stimulus under test
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
        lines = err.splitlines()
        assert "Traceback" not in err and proc.returncode in (0, 130), (delay, proc.returncode, err)
        if proc.returncode == 130:
            assert len(lines) == 1 and lines[0] in ("hilctl: interrupted", "run stopped: interrupted (SIGINT)"), err


def test_an_interrupted_run_says_which_signal(tmp_path, monkeypatch):
    from hilctl import loop

    real = loop.run_loop

    def interrupted(parts, progress=None, **kwargs):
        sent = []

        def ctrl_c_once(k):
            if k > 5 and not sent:
                sent.append(k)
                signal.raise_signal(signal.SIGINT)

        return real(parts, ctrl_c_once, **kwargs)

    monkeypatch.setattr(hilctl.experiment, "run_loop", interrupted)
    call = invoke("run", "-p", "sim", "--duration", "0.5", cwd=tmp_path)
    assert call.code == 130 and call.err_lines == ["run stopped: interrupted (SIGINT)"], call
    stop = [e for e in read_log(logs_in(tmp_path / "logs")[0]).events if e["kind"] == "stop"]
    assert stop[0]["reason"] == "interrupted (SIGINT)"


# --- 5.: URDF inertials -----------------------------------------------------------------------------


@pytest.mark.parametrize("old, new, expected", [
    ('<mass value="3.7"/>', '<mass value="${m}"/>', "inertial mass '${m}' is not a finite number"),
    ('<mass value="3.7"/>', '<mass value="-3.7"/>', "negative mass -3.7 kg"),
    ('ixx="0.010267499999999999"', 'ixx="nan"', "inertia ixx 'nan' is not a finite number"),
    ('ixx="0.010267499999999999"', 'ixx="-5"', "not positive semi-definite"),
    ('<origin xyz="0.0 -0.00193 -0.02561" rpy="0 0 0"/>\n      <mass', '<origin xyz="0 nan 0"/>\n      <mass',
     "inertial origin xyz='0 nan 0'"),
])
def test_a_urdf_inertial_that_cannot_be_parsed_or_is_not_physical_is_refused_naming_the_link(
        tmp_path, old, new, expected):
    text = (MODELS / "ur5.urdf").read_text()
    assert old in text
    (tmp_path / "bad.urdf").write_text(text.replace(old, new, 1))
    call = invoke(*FAST, "--set", f"robot.urdf={tmp_path / 'bad.urdf'}", cwd=tmp_path)
    one_error_line(call, "bad.urdf", "link 'shoulder_link'", expected)
    assert not (tmp_path / "logs").exists()


# --- 8.: hostile profiles ---------------------------------------------------------------------------

ALIAS_BOMB = "a: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
    f"{c}: &{c} [{','.join(['*' + p] * 9)}]\n" for p, c in zip("abcdef", "bcdefg", strict=True)) + "description: *g\n"


@pytest.mark.parametrize("name, content, expected", [
    ("latin1.yaml", b"description: caf\xe9\n", "not UTF-8 text (byte 0xe9 at offset 16)"),
    ("deep.yaml", b"description: " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested deeper than 32 levels"),
    ("bomb.yaml", ALIAS_BOMB.encode(), "YAML nodes once its aliases are expanded; the limit is 100,000"),
    ("huge.yaml", b"description: " + b"x" * 2_000_000 + b"\n", "the limit is 1,000,000"),
    ("dup.yaml", b"rate_hz: 100\nrate_hz: 200\n", "dup.yaml:2:1: malformed YAML: duplicate key 'rate_hz'"),
    ("long.yaml", b"description: " + b"x" * 20_000 + b"\n", "String should have at most 10000 characters"),
])
def test_hostile_profile_files_are_one_line_errors(tmp_path, name, content, expected):
    (tmp_path / name).write_bytes(content)
    started = time.perf_counter()
    call = invoke("run", "-p", name, "--duration", "0.02", cwd=tmp_path)
    line = one_error_line(call, name, expected)
    # A wall-clock bound kept on purpose: what is bounded is work done (expanding a bomb, reading 42 MB), which
    # no readiness signal or injected clock stands for; 60 s is generous, the fault took minutes.
    assert len(line) < 400 and time.perf_counter() - started < 60  # not the minutes a bomb or 42 MB took


def test_a_fifo_given_as_a_profile_a_log_or_found_in_profiles_never_hangs(tmp_path):
    os.mkfifo(tmp_path / "fifo.yaml")
    os.mkfifo(tmp_path / "fifo.mcap")
    one_error_line(invoke("run", "-p", "fifo.yaml", cwd=tmp_path), "fifo.yaml", "a FIFO, not a regular file")
    one_error_line(invoke("report", "fifo.mcap", cwd=tmp_path), "fifo.mcap", "a FIFO, not a regular file")
    (tmp_path / "profiles").mkdir()
    os.mkfifo(tmp_path / "profiles" / "stuck.yaml")
    call = invoke("profiles", cwd=tmp_path)
    assert call.code == 0 and re.search(r"stuck\s+\(unreadable: cannot read: it is a FIFO", call.out), call


def test_names_longer_than_the_file_system_allows_are_one_line(tmp_path):
    one_error_line(invoke("run", "-p", "x" * 300, cwd=tmp_path), "the limit is 255")
    one_error_line(invoke("report", "y" * 300 + ".mcap", cwd=tmp_path), "the limit is 255")
    (tmp_path / ("p" * 250 + ".yaml")).write_text("duration_s: 0.02\n")
    check_contract(call := invoke("run", "-p", "p" * 250 + ".yaml", cwd=tmp_path))
    assert call.code == 0  # the log's name is cut to fit


def test_a_profile_path_that_is_a_directory_is_named_so(tmp_path):
    (tmp_path / "d.yaml").mkdir()
    one_error_line(invoke("run", "-p", "d.yaml", cwd=tmp_path), "d.yaml: is a directory, not a profile file")


# --- 9.: text reaching the terminal -----------------------------------------------------------------


def test_markup_and_escapes_in_names_are_printed_as_text(tmp_path):
    joint = "[bold red]pan\x1b[2J"
    text = (MODELS / "ur5.urdf").read_text().replace('"shoulder_pan_joint"', f'"{joint.replace(chr(27), "&#27;")}"')
    (tmp_path / "m.urdf").write_text(text)
    (tmp_path / "profiles").mkdir()
    (tmp_path / "profiles" / "[red]x.yaml").write_text(
        "description: \"[link=file:///etc]click[/link] \\e[31m :-1:\"\nrobot:\n  urdf: ../m.urdf\nduration_s: 0.02\n")
    call = invoke("run", "-p", "[red]x", cwd=tmp_path)
    check_contract(call)
    assert call.code == 0 and "\x1b" not in call.out + call.err
    assert "[bold red]pan\\x1b[2J" in call.out and "[red]x" in call.out
    log = logs_in(tmp_path / "logs")[0]
    for args in (("report", str(log)), ("compare", str(log), str(log))):
        check_contract(call := invoke(*args, cwd=tmp_path))
        assert call.code == 0 and "\x1b" not in call.out and "pan\\x1b[2J" in call.out, call
    check_contract(call := invoke("profiles", cwd=tmp_path))
    assert "[link=file:///etc]click[/link] \\x1b[31m :-1:" in call.out
    one_error_line(invoke("sweep", "--random", "plant.noise_std=loguniform:-1:1", cwd=tmp_path),
                   "loguniform:-1:1")


# --- 10.: damaged logs ------------------------------------------------------------------------------


def chunk_offsets(path: Path) -> list[int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [i.chunk_start_offset for i in make_reader(f).get_summary().chunk_indexes]


def test_one_flipped_byte_loses_one_chunk_not_the_rest(tmp_path):
    path = write_log(tmp_path / "ok.mcap", cycles=5000, values=noise)
    whole = read_log(path)
    starts = chunk_offsets(path)
    assert len(starts) >= 4
    raw = bytearray(path.read_bytes())
    raw[starts[1] + 200] ^= 0x10
    (tmp_path / "cut.mcap").write_bytes(path.read_bytes()[: starts[-1] + 100])
    cut = read_log(tmp_path / "cut.mcap")
    for name, data, before in (("flipped.mcap", raw, whole), ("flipped-and-cut.mcap", raw[: starts[-1] + 100], cut)):
        (tmp_path / name).write_bytes(data)
        log = read_log(tmp_path / name)
        lost = np.setdiff1d(before.k, log.k)
        assert not log.complete and 0 < lost.size < 1500 and lost.max() < 2500, (name, lost.size)
        assert "1 chunk failed to read" in log.warnings[0]
        call = invoke("report", str(tmp_path / name), cwd=tmp_path)
        check_contract(call)
        assert call.code == 0 and "damaged" in call.err_lines[0]


def test_a_bit_flip_in_the_metadata_is_reported(tmp_path):
    path = write_log(tmp_path / "ok.mcap")
    raw = path.read_bytes()
    at = raw.index(b"nftsmc")
    (tmp_path / "meta.mcap").write_bytes(raw[:at] + b"nftsmd" + raw[at + 6:])
    log = read_log(tmp_path / "meta.mcap")
    assert any("metadata fails its checksum" in w for w in log.warnings)
    call = invoke("report", str(tmp_path / "meta.mcap"), cwd=tmp_path)
    assert call.code == 0 and "metadata fails its checksum" in call.err


def test_a_log_cut_by_a_full_disk_is_readable(tmp_path, monkeypatch):
    """The disk fills up at every point of the first chunks: what reached it always reads (with zero
    cycles at worst), as `run` promises."""
    real = hilctl.log.create_exclusive

    class FillsUp:
        def __init__(self, f, room):
            self.f, self.room = f, room

        def write(self, data):
            if len(data) > self.room:
                self.f.write(bytes(data[: self.room]))
                self.room = 0
                raise OSError(errno.ENOSPC, "No space left on device")
            self.room -= len(data)
            return self.f.write(data)

        def __getattr__(self, name):
            return getattr(self.f, name)

    for room in (100, 2_000, 20_000, 300_000, 1_000_000):
        path = tmp_path / f"full-{room}.mcap"
        monkeypatch.setattr(hilctl.log, "create_exclusive", lambda p, room=room: FillsUp(real(p), room))
        with pytest.raises(HilctlError, match="No space left"):
            write_log(path, cycles=3000, values=noise)
        if room < 100 + 50:
            continue  # not even the header
        log = read_log(path)
        assert not log.complete and len(log.k) < 2000


@pytest.mark.parametrize("damage", ["payload", "schema", "length"])
def test_corrupt_payloads_schemas_and_absurd_lengths_are_one_line_errors(tmp_path, damage):
    from mcap.writer import Writer

    from hilctl.cycle_codec import file_descriptor_set

    path = tmp_path / f"{damage}.mcap"
    if damage == "length":  # in a file cut before its summary, where the records' own lengths are read
        raw = bytearray(write_log(tmp_path / "ok.mcap", cycles=5000, values=noise).read_bytes())
        starts = chunk_offsets(tmp_path / "ok.mcap")
        for at in starts[1:3]:
            raw[at + 1:at + 9] = (2**62).to_bytes(8, "little")
        path.write_bytes(raw[: starts[-1] + 10])
    else:
        with open(path, "wb") as f:
            w = Writer(f)
            w.start()
            schema = w.register_schema("hilctl.Cycle", "protobuf",
                                       file_descriptor_set() if damage == "payload" else b"\xff\xfe garbage")
            fields = ",".join(CYCLE_FIELDS)
            ch = w.register_channel("/hil/cycle", "protobuf", schema, {"fields": fields, "joints": "6"})
            for k in range(10):
                w.add_message(ch, k, b"\x0a\xff\xff\xff\xff\x0f" + bytes(20), k)
            w.finish()
    call = invoke("report", str(path), cwd=tmp_path)
    check_contract(call, damage)
    if damage == "length":
        assert call.code == 0 and "damaged" in call.err
    else:
        one_error_line(call, f"cannot read log {path}", "malformed hilctl data")


# --- 11.: output ------------------------------------------------------------------------------------


def test_plot_onto_a_file_or_under_a_file_is_one_line(tmp_path):
    log = write_log(tmp_path / "ok.mcap")
    (tmp_path / "afile").write_text("x")
    one_error_line(invoke("report", str(log), "--plot", "afile", cwd=tmp_path), "--plot afile: is a file")
    one_error_line(invoke("report", str(log), "--plot", "afile/sub", cwd=tmp_path), "--plot afile/sub",
                   "Not a directory")
    one_error_line(invoke("compare", str(log), str(log), "--plot", "/dev/full/figs", cwd=tmp_path),
                   "--plot /dev/full/figs")


def test_report_json_on_stdout_with_plots_stays_json(tmp_path):
    log = write_log(tmp_path / "ok.mcap")
    call = invoke("report", str(log), "--json", "-", "--plot", "figs", cwd=tmp_path)
    assert call.code == 0 and json.loads(call.out)["cycles"] == 50 and "figures in" in call.err


def test_stdout_that_fails_is_one_line_after_a_completed_run(tmp_path):
    """A closed pipe (`| true`), a full device and an ASCII-only terminal: the run completes and its
    log is whole; a stdout that could not take the output is said once on stderr (exit 1)."""
    import contextlib
    import io

    read_end, write_end = os.pipe()
    os.close(read_end)
    closed_pipe, full = open(write_end, "w"), open("/dev/full", "w")
    for target, why in ((closed_pipe, "Broken pipe"), (full, "No space left on device")):
        call = invoke(*FAST, cwd=tmp_path, stdout=target)
        assert call.code == 1 and call.err_lines == [
            f"hilctl: error: cannot write to standard output ({why}); what was printed there is lost"], call
        with contextlib.suppress(OSError):
            target.close()

    ascii_out = io.TextIOWrapper(io.BytesIO(), encoding="ascii", errors="strict")
    call = invoke(*FAST, cwd=tmp_path, stdout=ascii_out)
    assert call.code == 0 and not call.err_lines, call
    assert all(read_log(p).complete for p in logs_in(tmp_path / "logs"))


# --- 12. and 13. ------------------------------------------------------------------------------------


def test_an_unknown_python_can_interface_is_one_line(tmp_path):
    call = invoke("run", "-p", "canbus", "--emulate", "--yes", "--duration", "0.02", "--interface", "nosuch",
                  cwd=tmp_path)
    one_error_line(call, "python-can has no interface 'nosuch'", "socketcan")


def test_set_with_an_empty_key_part_is_blamed_on_the_set(tmp_path):
    one_error_line(invoke(*FAST, "--set", ".=5", cwd=tmp_path), "--set '.=5'", "not a dotted key")


def test_a_bad_set_of_driver_params_is_blamed_on_the_set(tmp_path):
    call = invoke("run", "-p", "canbus", "--emulate", "--yes", "--set", "driver.params.t_max=abc", cwd=tmp_path)
    line = one_error_line(call, "--set driver.params.t_max=abc: driver.params.t_max")
    assert "canbus.yaml" not in line


def test_an_unknown_injected_motor_fault_is_refused(tmp_path):
    call = invoke("run", "-p", "canbus", "--emulate", "--yes", "--set",
                  "emulator.faults.motor_fault={2: [0.1, overlaod]}", cwd=tmp_path)
    one_error_line(call, "joint 2: unknown fault 'overlaod' for driver mit", "overload")


def test_a_fault_line_is_one_line_however_narrow_the_terminal(tmp_path, monkeypatch):
    from hilctl import cli_app

    monkeypatch.setattr(cli_app.err_console, "_width", 30)
    call = invoke("run", "-p", "sim", "--duration", "0.5", "--set", "safety.max_tracking_error=1e-9", cwd=tmp_path)
    check_contract(call)
    assert call.code == 1 and len(call.err_lines) == 1 and "tracking error" in call.err_lines[0]


def test_numpy_warnings_are_not_printed_raw(tmp_path):
    path = write_log(tmp_path / "nan.mcap", values=lambda k, n: np.full((n, N), np.nan))
    call = invoke("report", str(path), cwd=tmp_path)
    check_contract(call)
    assert call.code == 0 and "RuntimeWarning" not in call.err


def test_the_sweep_report_counts_each_point_once(tmp_path):
    call = invoke("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--no-logs", "-j", "1", "--out", "s",
                  cwd=tmp_path)
    assert call.code == 0, call
    table = tmp_path / "s" / "results.csv"
    lines = table.read_text().splitlines()
    unknown = ",".join(["0123456789ab", *lines[1].split(",")[1:]])
    table.write_text("\n".join([*lines, lines[1], lines[2], unknown, lines[1].replace("completed", "completed,x")])
                     + "\n")
    call = invoke("report", "s", "--json", "-", cwd=tmp_path)
    data = json.loads(call.out)
    assert data["finished"] == 2 and data["groups"][0]["seeds"] == 2
    assert data["ignored_rows"] == {"duplicated": 2, "unknown": 1}
    assert "duplicated" in invoke("report", "s", cwd=tmp_path).out


def test_a_huge_grid_is_refused_and_a_sweep_estimates_its_time(tmp_path):
    values = ",".join(str(1 + i / 1e4) for i in range(10_000))
    started = time.perf_counter()
    call = invoke("sweep", "--grid", f"plant.uncertainty.mass_scale={values}", cwd=tmp_path)
    one_error_line(call, "10,000 points, over the limit of 2,000 (--max-points)")
    # A wall-clock bound kept on purpose, generous (see test_hostile_profile_files_are_one_line_errors): work done.
    assert time.perf_counter() - started < 60  # refused before 10,000 profiles are built (minutes)
    call = invoke("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--no-logs", "-j", "1", "--out", "s",
                  cwd=tmp_path)
    assert call.code == 0 and re.search(r"2 points; local backend, 1 workers; about \d+ s on an idle machine",
                                        call.out), call.out


def test_the_dask_backend_is_quiet_and_opens_no_dashboard(tmp_path):
    pytest.importorskip("distributed")
    call = program("sweep", "-p", "sim", "--seeds", "2", "--duration", "0.02", "--no-logs", "-j", "1",
                  "--backend", "dask", "--out", "s", cwd=tmp_path)
    assert call.code == 0 and call.err_lines == [], call.err
    assert "8787" not in call.out + call.err


# --- the guard (Required 4) -------------------------------------------------------------------------


def test_an_unexpected_exception_is_one_line_naming_a_file_with_the_traceback(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("boom\nsecond line")

    monkeypatch.setattr("hilctl.profile.load_profile", broken)
    with pytest.raises(RuntimeError, match="boom"):  # under the suite: it fails the test that meets it
        invoke(*FAST, cwd=tmp_path)
    monkeypatch.delenv("HILCTL_RAISE_INTERNAL_ERRORS")
    call = invoke(*FAST, cwd=tmp_path)
    assert call.code == 1 and len(call.err_lines) == 1, call
    match = re.fullmatch(r"hilctl: internal error: RuntimeError: boom, details in (\S+)", call.err_lines[0])
    assert match, call.err
    details = Path(match[1])
    try:
        assert "Traceback" in details.read_text() and "in broken" in details.read_text()
    finally:
        details.unlink()


def test_a_ctrl_c_that_lands_in_a_callback_is_not_printed_and_stops_at_the_next_checkpoint(capfd):
    """Python cannot raise from a weakref's callback (the fuzzer's Ctrl-C landed in one of importlib's
    during the start-up imports) and prints "Exception ignored" with a traceback: hilctl's unraisable hook
    keeps it quiet, and the interrupt, noted, is raised at the command's next checkpoint."""
    import weakref

    from hilctl import cli
    from hilctl.cli_app import checkpoint

    def raise_in_callback(_ref):
        cli._on_sigint(signal.SIGINT, None)

    class Thing:
        pass

    previous_hook, sys.unraisablehook = sys.unraisablehook, cli._unraisable
    try:
        thing = Thing()
        ref = weakref.ref(thing, raise_in_callback)
        del thing  # the callback runs here, and its KeyboardInterrupt goes to the hook
        assert ref() is None and cli.interrupt_state["seen"] == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            checkpoint()
    finally:
        sys.unraisablehook = previous_hook
        cli.interrupt_state["seen"] = None
    err = capfd.readouterr().err
    assert "Exception ignored" not in err and "Traceback" not in err, err


def test_hilctl_emulate_stops_on_a_ctrl_c_that_a_finalizer_swallowed(tmp_path, monkeypatch):
    """`hilctl emulate` serves until Ctrl-C. A SIGINT that lands in a finalizer (the serving loop starts
    with a full collection) is noted but never raised: the loop still stops on it, and the command ends
    as on any Ctrl-C ("stopped; handled …", exit 0), instead of serving on."""
    import hilctl.emulator
    from hilctl import cli

    def serve_until_stopped(server, bus, stop, **_):
        cli.interrupt_state["seen"] = "SIGINT"  # what _on_sigint notes before its raise is swallowed
        for _ in range(1000):
            if stop.is_set():
                return
            time.sleep(0.001)
        raise AssertionError("serve was never told to stop")

    monkeypatch.setattr(hilctl.emulator, "serve", serve_until_stopped)
    call = invoke("emulate", "-p", "canbus", "--port", "0", cwd=tmp_path)
    assert call.code == 0, call.err
    assert "stopped; handled 0 frames, 0 errors" in call.out and "Traceback" not in call.err
