"""The `hilctl` command line through its installed entry point, in a subprocess.

Runs are short (0.05-0.2 s simulated) and always write their logs under tmp_path.
"""

from __future__ import annotations

import re
import signal
import subprocess
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import orjson
import pytest
import yaml
from cli_calls import HILCTL, hilctl, logs_in, ok, sole_error_line, start, wait_for_log
from conftest import wait_until
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from hilctl import __version__ as HILCTL_VERSION
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.log_format import CYCLE_TOPIC, EVENT_TOPIC, METADATA_NAME
from hilctl.log_reader import read_log
from hilctl.registry import CONTROLLERS, JOINT_AGGREGATES, OBSERVER_KINDS, SWEEP_BACKENDS

PAPER_CONTROLLERS = ["nftsmc", "e-nftsmc", "e-e-nftsmc"]
N_JOINTS = 6
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
LOG_NAME = re.compile(r"^(?P<stamp>\d{8}-\d{6})-(?P<profile>[a-z]+)-(?P<controller>[a-z-]+)\.mcap$")


def run_ok(*args: str, cwd: Path):
    """`hilctl run ARGS` (cli_calls.ENV: a wide terminal, so rich neither wraps nor truncates the text under
    test), exit 0 without a traceback."""
    return ok(hilctl("run", *args, cwd=cwd))


def protobuf_class(schema):
    """A message class from the schema stored in the log, as any protobuf reader would build it."""
    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def cycle_dict(msg) -> dict:
    """k, t and the arrays the message carries (proto3 has no presence: empty arrays are absent)."""
    arrays = {f.name: list(getattr(msg, f.name)) for f in msg.DESCRIPTOR.fields if f.name not in ("k", "t")}
    return {"k": msg.k, "t": msg.t, **{name: v for name, v in arrays.items() if v}}


def read_raw(path: Path) -> tuple[list[dict], list[dict], dict[str, str]]:
    """Cycles, events and the `hilctl` metadata, with the mcap library only."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages(topics=[CYCLE_TOPIC]))
    Cycle = protobuf_class(messages[0][0]) if messages else None
    cycles = [cycle_dict(Cycle.FromString(m.data)) for _, _, m in messages]
    with open(path, "rb") as f:
        reader = make_reader(f)
        events = [orjson.loads(m.data) for _, _, m in reader.iter_messages(topics=[EVENT_TOPIC])]
    with open(path, "rb") as f:
        records = [m for m in make_reader(f).iter_metadata() if m.name == METADATA_NAME]
    assert len(records) == 1
    return cycles, events, dict(records[0].metadata)


@pytest.fixture
def work(tmp_path: Path) -> Path:
    """An empty working directory (no ./profiles, no ./logs) for the subprocess."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    return cwd


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim_run")
    log_dir = root / "logs"
    call = run_ok("--profile", "sim", "--duration", "0.2", "--set", f"log.dir={log_dir}", cwd=root)
    return call, log_dir


# --- help and listing -----------------------------------------------------------------------------


def test_entry_point_is_installed():
    assert HILCTL.is_file(), HILCTL


def test_top_level_help(work):
    call = hilctl("--help", cwd=work)
    assert call.code == 0
    assert "Usage: hilctl" in call.out
    assert "run" in call.out and "profiles" in call.out


def test_run_help_lists_the_options(work):
    call = hilctl("run", "--help", cwd=work)
    assert call.code == 0, call.err
    for option in ("--profile", "--set", "--duration", "--controller", "--seed"):
        assert option in call.out, option


def test_profiles_lists_the_shipped_ones_with_descriptions(work):
    call = hilctl("profiles", cwd=work)
    assert call.code == 0, call.err
    lines = {line.split()[0]: " ".join(line.split()[1:]) for line in call.out.splitlines() if line.strip()}
    for name in ("sim", "paper"):
        description = yaml.safe_load((Path(__file__).parents[1] / "profiles" / f"{name}.yaml").read_text())[
            "description"]
        assert lines[name] == description


def test_profiles_includes_local_profiles(work):
    (work / "profiles").mkdir()
    (work / "profiles" / "mine.yaml").write_text("description: my own profile\nextends: sim\n")
    call = hilctl("profiles", cwd=work)
    assert call.code == 0, call.err
    assert re.search(r"^\s*mine\s+my own profile\s*$", call.out, re.M), call.out
    assert re.search(r"^\s*sim\s", call.out, re.M)


# --- version, names, completion ---------------------------------------------------------------------

# The options that take a name, and the names: the registries', never a list of the command line's own.
NAMED_OPTIONS = [
    ("run", "--controller", list(CONTROLLERS)),
    ("replay", "--controller", list(CONTROLLERS)),
    ("sweep", "--controller", list(CONTROLLERS)),
    ("replay", "--observer", ["auto", *OBSERVER_KINDS]),
    ("sweep", "--backend", list(SWEEP_BACKENDS)),
]


def test_version_prints_the_packages_version(work):
    call = ok(hilctl("--version", cwd=work))
    assert call.out == f"hilctl {HILCTL_VERSION}\n" and call.err == ""


@pytest.mark.parametrize("command, option, names", [
    *NAMED_OPTIONS,
    ("report", "--joint", [*JOINT_AGGREGATES, "N", "NAME"]),  # joints' own names: the sweep's, at run time
], ids=lambda x: x if isinstance(x, str) else None)
def test_help_lists_the_names_an_option_takes(work, command, option, names):
    out = ok(hilctl(command, "--help", cwd=work)).out
    (line,) = [line for line in out.splitlines() if re.match(rf"^\W*{option}\b", line)]
    assert re.search(rf"[<\[\s]{re.escape('|'.join(names))}[>\]\s]", line), line


@pytest.mark.parametrize("command, option, names", NAMED_OPTIONS, ids=lambda x: x if isinstance(x, str) else None)
def test_an_unknown_name_is_one_line_naming_the_known_ones_and_exit_2(work, command, option, names):
    args = [command, *(["LOG.mcap"] if command == "replay" else []), option, "nope"]
    call = hilctl(*args, cwd=work)
    assert call.code == 2, f"exit {call.code}\nstdout:\n{call.out}\nstderr:\n{call.err}"
    sole_error_line(call, f"'{option}'", "'nope' is not one of", *(f"'{name}'" for name in names))
    assert not any(work.iterdir())  # refused before anything is read or made


@pytest.mark.parametrize("args, parts", [
    (["report", "x.mcap", "--band", "wide"], ["'--band'", "number", "hilctl report --help"]),
    (["run", "--frobnicate"], ["No such option: --frobnicate", "hilctl run --help"]),
    (["sweep", "--workers", "0"], ["'--workers'", "hilctl sweep --help"]),
    (["--frobnicate"], ["No such option: --frobnicate", "hilctl --help"]),
    (["--version=3"], ["'--version' does not take a value", "hilctl --help"]),
], ids=["not-a-number", "unknown-option", "out-of-range", "unknown-top-level-option", "top-level-flag-with-value"])
def test_any_bad_option_is_one_line_naming_it_and_exit_2(work, args, parts):
    """Not Typer's usage and panel: one line, the option, and where the help is."""
    call = hilctl(*args, cwd=work)
    assert call.code == 2, f"exit {call.code}\nstdout:\n{call.out}\nstderr:\n{call.err}"
    sole_error_line(call, *parts)
    assert not any(work.iterdir())


def test_shell_completion_is_offered_and_completes_the_names(work):
    out = ok(hilctl("--help", cwd=work)).out
    assert "--install-completion" in out and "--show-completion" in out
    # Typer takes the shell from the parent process where it can (under `sh -c`: "Shell sh not supported")
    # and then ignores the argument; without detection the argument names it.
    script = ok(hilctl("--show-completion", "bash", cwd=work,
                       env={"_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"})).out
    assert "_HILCTL_COMPLETE=complete_bash" in script and "complete " in script
    for command, option, names in NAMED_OPTIONS:
        words = ["hilctl", command, option, ""]
        call = ok(hilctl(cwd=work, env={"_HILCTL_COMPLETE": "complete_bash", "COMP_WORDS": " ".join(words),
                                        "COMP_CWORD": str(len(words) - 1)}))
        assert call.out.split() == names, (command, option, call.out)
    words = ["hilctl", "run", "--controller", "e-"]
    call = ok(hilctl(cwd=work, env={"_HILCTL_COMPLETE": "complete_bash", "COMP_WORDS": " ".join(words),
                                    "COMP_CWORD": "3"}))
    assert call.out.split() == [name for name in CONTROLLERS if name.startswith("e-")]


# --- a sim run ------------------------------------------------------------------------------------


def test_sim_run_prints_a_per_joint_table_and_the_log_path(sim_run):
    call, log_dir = sim_run
    (path,) = logs_in(log_dir)
    out = call.out
    assert "e-e-nftsmc" in out and "ekf-eso" in out
    for i, joint in enumerate(JOINTS, start=1):
        row = re.search(rf"{i} {joint}\b(.*)$", out, re.M)
        assert row, f"no row for joint {i} {joint}:\n{out}"
        numbers = re.findall(r"-?\d+\.\d+|—", row.group(1))
        assert len(numbers) == 5, row.group(0)
    assert re.search(rf"log: {re.escape(str(path))} \(200 cycles\)", out), out


def test_sim_run_ends_its_progress_line_at_the_runs_end(sim_run):
    """Off a terminal the progress line is printed once, at the end: the run's name, all of it done, and its
    simulated time (200 cycles at 1 kHz)."""
    call, _ = sim_run
    assert re.search(r"^sim · e-e-nftsmc [ ━]+ 100% t = 0\.20 s \d+:\d\d:\d\d$", call.out, re.M), call.out


@pytest.mark.parametrize(("width", "description"), [(120, "canbus-fd · e-e-nftsmc"), (50, "canbus-fd · e-e-nftsmc"),
                                                    (40, r"canbus-fd · [\w-]*…")])  # too narrow: the name cut
def test_on_a_terminal_the_progress_line_is_redrawn_in_place_within_its_width(monkeypatch, width, description):
    """On a terminal the line is redrawn where it stands (a carriage return, the line, the rest of it
    cleared), never wider than the terminal: a wider one would wrap and each redraw start a new line."""
    import io

    from rich.console import Console

    import hilctl.cli_app

    out = io.StringIO()
    monkeypatch.setattr(hilctl.cli_app, "console", Console(file=out, force_terminal=True, width=width))
    monkeypatch.setattr(hilctl.cli_app.RunProgress, "REDRAW_S", 0.001)
    with hilctl.cli_app.RunProgress("canbus-fd · e-e-nftsmc", 10_000, 1e-3) as progress:
        progress.update(4_500)
        wait_until(lambda: " 45% " in out.getvalue(), what="a redraw after the update")
        progress.update(10_000)
    draws = out.getvalue().split("\r")[1:]
    assert draws[-1].endswith("\x1b[K\n") and all(d.endswith("\x1b[K") for d in draws[:-1])
    visible = [re.sub(r"\x1b\[[0-9;]*[mK]", "", d).rstrip("\n") for d in draws]
    assert all(len(v) <= width for v in visible), visible
    halfway = next(v for v in visible if " 45% " in v)
    assert re.fullmatch(rf"{description} ━* +45% t = 4\.50 s 0:00:\d\d", halfway), halfway
    assert re.fullmatch(rf"{description} ━* 100% t = 10\.00 s 0:00:\d\d", visible[-1]), visible[-1]


def test_sim_run_logs_200_cycles(sim_run):
    _, log_dir = sim_run
    (path,) = logs_in(log_dir)
    m = LOG_NAME.match(path.name)
    assert m and m["profile"] == "sim" and m["controller"] == "e-e-nftsmc", path.name
    cycles, events, _ = read_raw(path)
    assert len(cycles) == 200
    k = np.array([c["k"] for c in cycles])
    t = np.array([c["t"] for c in cycles])
    assert k.tolist() == list(range(200))
    np.testing.assert_allclose(t, k / 1000, rtol=0, atol=1e-12)
    for c in cycles:
        assert set(c) == {"k", "t", *CYCLE_FIELDS, *TRUTH_FIELDS}
        for name in (*CYCLE_FIELDS, *TRUTH_FIELDS):
            assert len(c[name]) == N_JOINTS, name
    q_true = np.array([c["q_true"] for c in cycles])
    assert np.all(np.isfinite(q_true))
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    assert "fault" not in kinds


def test_sim_run_metadata(sim_run):
    _, log_dir = sim_run
    (path,) = logs_in(log_dir)
    _, _, meta = read_raw(path)
    assert meta["profile_name"] == "sim"
    assert meta["seed"] == "1"
    assert meta["controller"] == "e-e-nftsmc"
    assert meta["observer"] == "ekf-eso"
    assert meta["duration_s"] == "0.2"
    assert meta["hilctl_version"] == HILCTL_VERSION
    for key in ("pinocchio_version", "numpy_version", "python_version"):
        assert re.match(r"^\d+\.\d+", meta[key]), (key, meta[key])
    profile = yaml.safe_load(meta["profile"])
    assert isinstance(profile, dict)
    assert profile["controllers"] == ["e-e-nftsmc"]
    assert profile["observer"]["kind"] == "ekf-eso"
    assert profile["seed"] == 1
    assert profile["duration_s"] == 0.2
    assert profile["log"]["dir"] == str(log_dir)


def test_sim_run_log_reads_back(sim_run):
    _, log_dir = sim_run
    (path,) = logs_in(log_dir)
    data = read_log(path)
    assert data.complete and data.has_truth()
    assert data.k.tolist() == list(range(200))
    assert data.fields["q_meas"].shape == (200, N_JOINTS)


def test_paper_run_writes_one_log_per_strategy(work, tmp_path):
    log_dir = tmp_path / "logs"
    before = datetime.now(timezone.utc).replace(microsecond=0)
    call = run_ok("--profile", "paper", "--duration", "0.1", "--set", f"log.dir={log_dir}", cwd=work)
    after = datetime.now(timezone.utc)
    paths = logs_in(log_dir)
    assert len(paths) == 3, paths
    by_controller = {}
    for path in paths:
        m = LOG_NAME.match(path.name)
        assert m, path.name
        assert m["profile"] == "paper"
        stamp = datetime.strptime(m["stamp"], "%Y%m%d-%H%M%S").replace(tzinfo=timezone.utc)
        assert before - timedelta(seconds=1) <= stamp <= after, (stamp, before, after)  # UTC, not local
        by_controller[m["controller"]] = path
        assert str(path) in call.out
    assert sorted(by_controller) == sorted(PAPER_CONTROLLERS)
    for controller, path in by_controller.items():
        cycles, events, meta = read_raw(path)
        assert len(cycles) == 100
        assert meta["controller"] == controller
        assert meta["observer"] == CONTROLLERS[controller].observer
        assert meta["profile_name"] == "paper"
        assert yaml.safe_load(meta["profile"])["controllers"] == [controller]
        assert {"start", "stop"} <= {e["kind"] for e in events}
    # The summaries come out in the profile's order.
    positions = [call.out.index(f"paper · {c} (observer") for c in PAPER_CONTROLLERS]
    assert positions == sorted(positions)


def test_controller_and_seed_options_take_effect(work, tmp_path):
    log_dir = tmp_path / "logs"
    run_ok("--controller", "ctc-pd", "--seed", "7", "--duration", "0.05", "--set", f"log.dir={log_dir}", cwd=work)
    (path,) = logs_in(log_dir)
    assert LOG_NAME.match(path.name)["controller"] == "ctc-pd"
    cycles, _, meta = read_raw(path)
    assert len(cycles) == 50
    assert meta["controller"] == "ctc-pd"
    assert meta["observer"] == "none"
    assert meta["seed"] == "7"
    profile = yaml.safe_load(meta["profile"])
    assert profile["controllers"] == ["ctc-pd"]
    assert profile["seed"] == 7


def test_option_beats_set_on_the_command_line(work, tmp_path):
    log_dir = tmp_path / "logs"
    run_ok("--set", "seed=3", "--seed", "9", "--set", "duration_s=5", "--duration", "0.05",
           "--set", f"log.dir={log_dir}", cwd=work)
    (path,) = logs_in(log_dir)
    _, _, meta = read_raw(path)
    assert meta["seed"] == "9"
    assert meta["duration_s"] == "0.05"


def test_seed_makes_the_measurement_noise_reproducible(work, tmp_path):
    def q_meas(seed: str, name: str) -> np.ndarray:
        log_dir = tmp_path / name
        run_ok("--seed", seed, "--duration", "0.05", "--set", f"log.dir={log_dir}", cwd=work)
        (path,) = logs_in(log_dir)
        data = read_log(path)
        assert data.metadata["seed"] == seed
        return data.fields["q_meas"]

    first, again, other = q_meas("3", "a"), q_meas("3", "b"), q_meas("4", "c")
    assert first.shape == (50, N_JOINTS)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


# --- bad input ------------------------------------------------------------------------------------


def write_malformed(tmp_path: Path) -> Path:
    path = tmp_path / "broken.yaml"
    path.write_text("description: broken\nseed: 1\nrate_hz: 1000: 5\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("args, expected", [
    (["--profile", "no-such-profile"], ["unknown profile 'no-such-profile'", "sim", "paper"]),
    (["--set", "nope=1"], ["--set nope=1", "unknown key"]),
    (["--duration", "0"], ["--duration", "greater than 0"]),
    (["--duration", "-1"], ["--duration", "greater than 0"]),
    (["--controller", "nope"], ["'--controller'", "'nope' is not one of", *(f"'{c}'" for c in CONTROLLERS)]),
    (["--seed", "-1"], ["--seed -1"]),
    (["--set", "rate_hz.x=1"], ["--set rate_hz.x=1", "not a section"]),
    (["--set", "rate_hz"], ["--set 'rate_hz'", "KEY=VALUE"]),
    (["--set", "controller.reaching.eta=1.5"], ["--set controller.reaching.eta=1.5"]),
    (["--set", "robot.armature=[1,2]"], ["--set robot.armature=[1,2]", "2 values", "6 joints"]),
    (["--profile", "MALFORMED"], ["malformed YAML", ":3:"]),
    (["--profile", "MISSING"], ["not found"]),
], ids=["unknown-profile", "set-unknown-key", "duration-0", "duration-negative", "unknown-controller",
        "negative-seed", "set-through-scalar", "set-without-equals", "set-out-of-range", "wrong-length",
        "malformed-yaml", "missing-file"])
def test_bad_input_is_one_error_line_and_exit_2(work, tmp_path, args, expected):
    log_dir = tmp_path / "logs"
    if "MALFORMED" in args:
        path = write_malformed(tmp_path)
        args = [str(path) if a == "MALFORMED" else a for a in args]
        expected = [*expected, str(path)]
    if "MISSING" in args:
        path = tmp_path / "missing.yaml"
        args = [str(path) if a == "MISSING" else a for a in args]
        expected = [*expected, str(path)]
    short = [] if "--duration" in args else ["--duration", "0.05"]  # should the error not come, stay short
    call = hilctl("run", *args, *short, "--set", f"log.dir={log_dir}", cwd=work)
    assert call.code == 2, f"exit {call.code}\nstdout:\n{call.out}\nstderr:\n{call.err}"
    sole_error_line(call, *expected)
    assert not log_dir.exists() or not any(log_dir.iterdir())
    assert not (work / "logs").exists()


def test_unknown_command_is_a_usage_error(work, tmp_path):
    log_dir = tmp_path / "logs"
    call = hilctl("frobnicate", "--set", f"log.dir={log_dir}", cwd=work)
    assert call.code == 2
    assert "Traceback" not in call.err + call.out
    assert "frobnicate" in call.err
    assert not log_dir.exists()
    assert not (work / "logs").exists()


def test_unknown_option_is_a_usage_error(work, tmp_path):
    call = hilctl("run", "--frobnicate", cwd=work)
    assert call.code == 2
    assert "Traceback" not in call.err + call.out
    assert not (work / "logs").exists()


def test_no_arguments_shows_help(work):
    call = hilctl(cwd=work)
    assert call.code == 2  # no_args_is_help: click's usage-error exit code
    assert "Traceback" not in call.err + call.out
    assert "Usage: hilctl" in call.out + call.err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_run_closes_its_log_with_the_reason(tmp_path, sig):
    """Ctrl-C or SIGTERM mid-run: exit 130 within a couple of seconds, a complete, readable log up to the
    interruption with a stop event that says why."""
    proc = start("run", "--duration", "60", "--set", f"log.dir={tmp_path}", cwd=tmp_path)
    wait_for_log(proc, tmp_path, min_bytes=20_000)  # a chunk of cycles on disk: well inside the loop
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 130
    assert "Traceback" not in err
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and 0 < len(log.k) < 60_000
    assert log.k.tolist() == list(range(len(log.k)))
    stop = [e for e in log.events if e["kind"] == "stop"]
    assert len(stop) == 1 and "interrupted" in stop[0]["reason"]


def test_a_safety_fault_stops_the_run_and_is_in_the_log(tmp_path):
    """A supervision fault ends the run: exit 1, the reason on screen, and a readable log that holds every
    cycle up to the fault and a fault event with the same reason."""
    call = hilctl("run", "--duration", "1", "--set", f"log.dir={tmp_path}", "--set", "safety.max_tracking_error=0.001",
                  cwd=tmp_path)
    assert call.code == 1
    assert "Traceback" not in call.err and "tracking error" in call.err
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and 0 < len(log.k) < 1000
    kinds = [e["kind"] for e in log.events]
    assert kinds == ["start", "fault", "stop"]
    fault = log.events[1]
    assert "tracking error" in fault["reason"] and fault["reason"] == log.events[2]["reason"]
    # The last logged cycle is the one that tripped the fault, with the error that tripped it and no
    # torque applied; every cycle before it was inside the limit.
    assert np.max(np.abs(log.fields["e"][-1])) > 0.001 and np.all(np.abs(log.fields["e"][:-1]) <= 0.001)
    assert np.all(log.fields["tau_applied"][-1] == 0) and fault["detail"] == f"cycle {log.k[-1]}"


def test_hilctl_emulate_serves_until_interrupted(tmp_path):
    """`hilctl emulate` starts the emulated arm on the profile's driver and stops cleanly on Ctrl-C."""
    proc = start("emulate", "-p", "canbus", "--interface", "virtual", "--channel", "x", cwd=tmp_path)
    banner = proc.stdout.readline()  # printed once the arm answers: the readiness signal
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "emulating the mit arm of profile canbus on virtual:x" in banner and "stopped" in out
    assert "Traceback" not in err


class _Session:
    def __init__(self, consent: bool):
        self.needs_consent, self.interface, self.channel, self.emulated = consent, "socketcan", "can0", False

    def describe(self):
        return f"{self.interface}:{self.channel}"

    def preflight(self):
        from hilctl.canrun import PreflightRow

        return [PreflightRow(f"j{i}_joint", True, 0.0, True, None) for i in range(6)]


class _Exp:
    """What the preflight of `hilctl run` sees of an experiment on a (pretend) real bus."""

    def __init__(self, session):
        from hilctl.profile import load_profile

        self.session, self.bus_load, self.closed, self.consented = session, 0.65, False, False
        self.lp = load_profile("canbus")

    def connect(self):
        return self.session

    def close(self):
        self.closed = True


def test_torque_on_a_real_bus_needs_consent(monkeypatch):
    import typer

    from hilctl import cli_run
    from hilctl.errors import HilctlError

    monkeypatch.setattr(typer, "confirm", lambda *a, **k: False)
    exp = _Exp(_Session(consent=True))
    with pytest.raises(HilctlError, match="no consent"):
        cli_run.preflight(exp, yes=False)
    assert exp.closed
    monkeypatch.setattr(typer, "confirm", lambda *a, **k: pytest.fail("--yes must not prompt"))
    with_yes, virtual = _Exp(_Session(consent=True)), _Exp(_Session(consent=False))
    cli_run.preflight(with_yes, yes=True)
    cli_run.preflight(virtual, yes=False)  # the in-process virtual bus: no prompt
    for exp in (with_yes, virtual):  # past the preflight: consented, the bus left open for the run
        assert exp.consented and not exp.closed


def test_a_failed_preflight_refuses_torque_even_with_yes():
    from hilctl import cli_run
    from hilctl.canrun import PreflightRow
    from hilctl.errors import HilctlError

    session = _Session(consent=True)
    session.preflight = lambda: [PreflightRow("a_joint", True, 0.0, True, None),
                                 PreflightRow("b_joint", True, 4.0, False, None),
                                 PreflightRow("c_joint", False, float("nan"), False, None)]
    exp = _Exp(session)
    with pytest.raises(HilctlError, match="preflight failed for b_joint, c_joint"):
        cli_run.preflight(exp, yes=True)
    assert exp.closed


def test_a_bus_where_nothing_answers_refuses_torque():
    from hilctl import cli_run
    from hilctl.canrun import PreflightRow
    from hilctl.errors import HilctlError

    session = _Session(consent=True)
    session.preflight = lambda: [PreflightRow(f"j{i}_joint", False, float("nan"), False, None) for i in range(6)]
    with pytest.raises(HilctlError, match="preflight failed"):
        cli_run.preflight(_Exp(session), yes=True)


def compile_helpers(cache: Path) -> list[bytes]:
    """The command lines of the first-run compiling helpers whose NUMBA_CACHE_DIR is `cache` (a test's)."""
    ours, found = f"NUMBA_CACHE_DIR={cache}".encode(), []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            cmdline = (proc / "cmdline").read_bytes()
            if b"compile_helper" in cmdline and ours in (proc / "environ").read_bytes().split(b"\0"):
                found.append(cmdline)
        except OSError:  # a process that ended meanwhile, or another user's
            pass
    return found


def test_a_first_run_says_it_compiles_before_it_does_and_its_helper_ends_once_the_stretches_are_cached(tmp_path):
    """An empty kernel cache: the note comes first (it once came after the compilation it announced), the
    run completes with its cycles in the loop's Python and the simulated arm's kernels compiled beside it;
    the helper then compiles the compiled stretches and ends by itself once they are cached; the next run
    finds everything cached, says nothing, and compiles nothing. Where the stretches alone are missing, a
    helper is started after the run for them alone (as after a first run without an observer, whose
    kernels have no helper beside them)."""
    controller = "e-e-nftsmc"
    cache = tmp_path / "cache"
    env = {"NUMBA_CACHE_DIR": str(cache)}
    first = ok(hilctl("run", "-p", "sim", "-c", controller, "--duration", "0.05", cwd=tmp_path, env=env,
                      timeout=900))
    assert first.out.index("First run after installing") < first.out.index(f"sim · {controller}")
    assert any(cache.rglob("sim.rk4_periods-*.nbi"))
    wait_until(lambda: not compile_helpers(cache), 600, what="the helper done with the stretches")
    assert any(cache.rglob("sim_cycles.run_cycles-*.nbi"))
    cached = {path: path.stat().st_mtime_ns for path in cache.rglob("*.nbi")}
    again = ok(hilctl("run", "-p", "sim", "-c", controller, "--duration", "0.05", cwd=tmp_path, env=env,
                      timeout=300))
    assert "First run" not in again.out
    assert {path: path.stat().st_mtime_ns for path in cache.rglob("*.nbi")} == cached  # nothing compiled again
    # A helper that did not finish (killed with the machine): the next run leaves the stretches to another.
    for path in cache.rglob("sim_cycles.run_cycles-*"):
        path.unlink()
    third = ok(hilctl("run", "-p", "sim", "-c", controller, "--duration", "0.05", cwd=tmp_path, env=env,
                      timeout=300))
    assert "First run" not in third.out and "Compiling" not in third.out
    wait_until(lambda: not compile_helpers(cache), 600, what="the second helper done with the stretches")
    assert any(cache.rglob("sim_cycles.run_cycles-*.nbi"))


def test_a_first_runs_compiling_helper_ends_when_the_command_is_killed(tmp_path):
    """SIGKILL to the command while it compiles (no `finally` of its own runs): the helper, in a session of
    its own, sees its stdin end and stops, rather than compiling on as an orphan."""
    cache = tmp_path / "cache"
    proc = start("run", "-p", "sim", "--duration", "0.05", cwd=tmp_path, env={"NUMBA_CACHE_DIR": str(cache)},
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def helper_up():
        if proc.poll() is not None:
            raise AssertionError(f"the command ended (exit {proc.returncode}) before its helper was seen")
        return compile_helpers(cache)

    try:
        wait_until(helper_up, 120, what="the helper")
    finally:
        proc.kill()
        proc.wait()
    # At stdin's end it exits at once; left to finish its compilation it would take ten seconds or more
    # (on the fastest of these machines), and longer the slower the machine.
    wait_until(lambda: not compile_helpers(cache), 5, what="the helper gone within 5 s of the command")


def test_the_first_run_note_looks_in_numbas_cache_dir_where_one_is_set(tmp_path, monkeypatch):
    """`hilctl run` says it is compiling the kernels when their cache is empty: NUMBA_CACHE_DIR's, when set
    (the VM's), not the package's own folder, which then stays empty."""
    from hilctl.jit import cache_is_cold

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert cache_is_cold()
    (tmp_path / "work_main_hilctl").mkdir()
    (tmp_path / "work_main_hilctl" / "observers.ekf_step-40.py311.nbi").write_bytes(b"")
    assert not cache_is_cold()
