"""Issue 13's fuzzers: generated profiles, a corpus of broken logs and sweep folders, interrupts at random
moments, and runs and sweeps started together. Every call is held to one contract (cli_calls.check_contract):
exit 0; or exit 2 with one line and no traceback; or exit 1 with one fault line; an internal error raises.

Deterministic on any machine: Hypothesis derandomised without a database and without deadlines, fixed
seeds for the corpus and the delays, and waits on what can be seen (a log file appearing), never on
fixed sleeps alone."""

from __future__ import annotations

import json
import random
import signal
import tempfile
import time
import typing
from pathlib import Path

import numpy as np
import orjson
import pytest
import yaml
from cli_calls import check_contract, interpreter_start_s, invoke, start, wait_for_log
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.log import RunLog
from hilctl.log_reader import read_log
from hilctl.profile import Profile, Section

N = 6
PROFILE_EXAMPLES = 150
FUZZ = settings(max_examples=PROFILE_EXAMPLES, derandomize=True, database=None, deadline=None,
                suppress_health_check=list(HealthCheck), print_blob=True)

# --- generated profiles -------------------------------------------------------------------------

# Left alone: plant.kind (a CAN profile would ask for consent and open a real bus), log.dir (the log goes
# into the test's folder), duration_s (runs are 0.01 s; its range has a test of its own).
SKIPPED = {"plant.kind", "log.dir", "duration_s", "log"}


def leaf_keys(model: type[BaseModel] = Profile, prefix: str = "") -> list[str]:
    keys = []
    for name, info in model.model_fields.items():
        key = prefix + name
        if key in SKIPPED:
            continue
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, Section):
            keys += leaf_keys(ann, key + ".")
        else:
            keys.append(key)
    return keys


KEYS = leaf_keys()
SECTIONS = sorted({k.rsplit(".", 1)[0] for k in KEYS if "." in k})
NASTY_TEXT = ["[bold]x[/bold]", "\x1b[2J", ":-1:", "", " ", "ur5", "e-e-nftsmc", "none", "paper", "\u202e", "x" * 300,
              "../../etc/passwd", "${m}", "nan", "1e308", "[/]"]
numbers = st.one_of(
    st.floats(-3, 3), st.floats(0, 1e-3), st.sampled_from([0.0, -0.0, 1e-300, 1e5, 1e6, 1e7, 1e200, 1e308,
                                                            float("nan"), float("inf"), float("-inf")]),
    st.integers(-3, 20), st.sampled_from([10**6, 2**63, 2**64, -2**64]))
scalars = st.one_of(numbers, st.booleans(), st.none(), st.sampled_from(NASTY_TEXT), st.text(max_size=8))
values = st.one_of(scalars, st.lists(numbers, max_size=8), st.lists(scalars, max_size=3),
                   st.dictionaries(st.one_of(st.integers(-1, 8), st.sampled_from(NASTY_TEXT)),
                                   st.one_of(numbers, st.lists(st.one_of(numbers, st.sampled_from(NASTY_TEXT)),
                                                               max_size=3)), max_size=3))


DEFAULTS = Profile().model_dump(mode="json")


def _default(key: str):
    value = DEFAULTS
    for part in key.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


FLOAT_KEYS = [k for k in KEYS if isinstance(_default(k), float)]


def near_default(key: str):
    default = _default(key)
    if isinstance(default, bool) or default is None:
        return plausible
    if isinstance(default, (int, float)):
        scale = st.sampled_from([0.0, 0.5, 1.0, 2.0, 10.0, -1.0, 1e3])
        return scale.map(lambda x, d=default: type(d)(d * x) if d else type(d)(x))
    if isinstance(default, list) and default and isinstance(default[0], str):
        return st.lists(st.sampled_from(["nftsmc", "e-nftsmc", "e-e-nftsmc", "ctc-pd"]), min_size=1, max_size=3)
    return plausible


plausible = st.one_of(st.floats(0.001, 2.0), st.lists(st.floats(-1.0, 2.0), min_size=N, max_size=N),
                      st.integers(1, 5), st.sampled_from([1e-6, 1e-3, 0.0, 50.0, True, "ekf-eso", "paper", "ur5"]))


def _set(data: dict, key: str, value) -> None:
    *parents, last = key.split(".")
    for part in parents:
        data = data.setdefault(part, {}) if isinstance(data.get(part, {}), dict) else {}
    data[last] = value


@st.composite
def profiles(draw) -> tuple[str, str]:
    """(YAML text, what was done): a valid base, then changes to any key (any type, any value), unknown
    keys, sections replaced by values; and now and then the text itself cut or garbled."""
    data: dict = {"rate_hz": 1000.0, "controllers": [draw(st.sampled_from(["nftsmc", "e-nftsmc", "e-e-nftsmc",
                                                                            "ctc-pd"]))]}
    done = []
    for _ in range(draw(st.sampled_from([0, 1, 1, 1, 2, 2, 3]))):
        kind = draw(st.sampled_from(["key"] * 4 + ["plausible"] * 8 + ["non-finite"] * 2 + ["unknown", "section",
                                                                                            "extends"]))
        if kind == "non-finite":  # a float key that would otherwise be valid
            key = draw(st.sampled_from(FLOAT_KEYS))
            value = draw(st.sampled_from([float("nan"), float("inf"), float("-inf")]))
            if draw(st.booleans()):
                value = [0.1] * (N - 1) + [value]
        elif kind == "key":
            key, value = draw(st.sampled_from(KEYS)), draw(values)
        elif kind == "plausible":  # the default's type, scaled: runs start, some fault, a few go past a limit
            key = draw(st.sampled_from(KEYS))
            value = draw(near_default(key))
        elif kind == "unknown":
            key, value = draw(st.sampled_from(SECTIONS)) + "." + draw(st.sampled_from(["bogus", "Omega0", "1"])), 1
        elif kind == "section":
            key, value = draw(st.sampled_from(SECTIONS)), draw(scalars)
        else:
            key, value = "extends", draw(st.sampled_from(["sim", "paper", "nosuch", 5, "fuzz"]))
        _set(data, key, value)
        done.append(f"{key}={value!r}")
    text = yaml.safe_dump(data, allow_unicode=True)
    garble = draw(st.sampled_from(["none"] * 14 + ["cut", "tab", "bytes"]))
    if garble == "cut":
        text = text[: draw(st.integers(0, len(text)))]
    elif garble == "tab":
        text = text.replace("  ", "\t", 1)
    elif garble == "bytes":
        text = text + draw(st.sampled_from(["\n: :\n", "\n- [\n", "\nrate_hz: 5\n", "\n&a [*a]\n"]))
    return text, "; ".join(done) + f"; text {garble}", _non_finite(data) and garble == "none"


def _non_finite(value) -> bool:
    if isinstance(value, float):
        return not np.isfinite(value)
    if isinstance(value, dict):
        return any(_non_finite(v) for v in value.values())
    if isinstance(value, list):
        return any(_non_finite(v) for v in value)
    return False


@pytest.fixture(scope="module")
def fuzz_dir():
    with tempfile.TemporaryDirectory() as folder:
        yield Path(folder)


@FUZZ
@given(case=profiles())
def test_generated_profiles_keep_the_output_contract(fuzz_dir, case):
    text, what, non_finite = case
    (fuzz_dir / "fuzz.yaml").write_text(text, encoding="utf-8")
    call = invoke("run", "-p", "fuzz.yaml", "--duration", "0.01", "--set", f"log.dir={fuzz_dir / 'logs'}",
                  cwd=fuzz_dir)
    check_contract(call, f"{what}\n{text}")
    if non_finite:  # NaN or ±inf anywhere: refused as input (exit 2), never a run that faults (exit 1)
        assert call.code == 2, f"{what}\n{call.err}"
    if call.code == 2:
        assert "fuzz.yaml" in call.err or "--set" in call.err or "URDF" in call.err, call.err


# --- a corpus of broken logs ------------------------------------------------------------------------


def _noise(k: int, n_fields: int) -> np.ndarray:
    return np.random.default_rng(k).normal(size=(n_fields, N))


def _good_log(path: Path, cycles: int = 3000) -> bytes:
    log = RunLog(path, N, True, {"controller": "nftsmc", "joint_names": ",".join(f"j{i}" for i in range(N)),
                                 "transient_s": "0.5", "torque_limit": ",".join(["1.0"] * N)})
    log.event(0.0, "start", "run started")
    for k in range(cycles):
        log.write_cycle(k, k * 1e-3, _noise(k, len(CYCLE_FIELDS + TRUTH_FIELDS)))
    log.event(cycles * 1e-3, "stop", "completed")
    log.close()
    return path.read_bytes()


def _foreign(path: Path, schema: bytes, encoding: str, metadata: dict, payload: bytes, count: int = 20) -> bytes:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema_id = w.register_schema("hilctl.Cycle", encoding, schema)
        ch = w.register_channel("/hil/cycle", "protobuf", schema_id, metadata)
        for k in range(count):
            w.add_message(ch, k, payload, k)
        w.finish()
    return path.read_bytes()


def _records(raw: bytes) -> list[int]:
    """Offsets of the top-level records of an MCAP file."""
    at, out = 8, []
    while at + 9 <= len(raw):
        out.append(at)
        at += 9 + int.from_bytes(raw[at + 1:at + 9], "little")
    return out


def log_corpus(folder: Path) -> dict[str, bytes]:
    from hilctl.cycle_codec import CycleLayout, file_descriptor_set

    good = _good_log(folder / "good.mcap")
    rng = random.Random(13)
    corpus: dict[str, bytes] = {"empty": b"", "magic-only": good[:8], "text": b"not an mcap\n" * 10}
    for i in range(24):
        at = (len(good) * i) // 24 + rng.randrange(0, 64)
        corpus[f"cut-{at}"] = good[:at]
    for _ in range(40):
        raw = bytearray(good)
        at = rng.randrange(len(raw))
        raw[at] ^= 1 << rng.randrange(8)
        corpus[f"flip-{at}"] = bytes(raw)
    for _ in range(8):
        raw = bytearray(good)
        at = rng.randrange(len(raw) - 32)
        raw[at:at + 32] = bytes(rng.randrange(256) for _ in range(32))
        corpus[f"garbage-{at}"] = bytes(raw)
    for i, at in enumerate(_records(good)[:12]):
        for value in (2**63 - 1, 2**32):
            raw = bytearray(good)
            raw[at + 1:at + 9] = value.to_bytes(8, "little")
            corpus[f"length-{i}-{value}"] = bytes(raw)
            corpus[f"length-cut-{i}-{value}"] = bytes(raw[: len(raw) * 2 // 3])
    fields = ",".join(CYCLE_FIELDS)
    right = CycleLayout(CYCLE_FIELDS, N).encode(0, 0.0, np.zeros((len(CYCLE_FIELDS), N)))
    meta = {"fields": fields, "joints": str(N)}
    fds = file_descriptor_set()
    for name, args in {
        "schema-garbage": (b"\xff\xfe\x00 garbage", "protobuf", meta, right),
        "schema-json": (b"{}", "jsonschema", meta, b'{"k": 1}'),
        "payload-garbage": (fds, "protobuf", meta, b"\x0a\xff\xff\xff\xff\x0f" + bytes(30)),
        "payload-short": (fds, "protobuf", meta, right[:-8]),
        "payload-empty": (fds, "protobuf", meta, b""),
        "no-fields": (fds, "protobuf", {"joints": "6"}, right),
        "unknown-field": (fds, "protobuf", {"fields": "q_des,bogus", "joints": "6"}, right),
        "joints-99": (fds, "protobuf", {"fields": fields, "joints": "99"}, right),
        "joints-text": (fds, "protobuf", {"fields": fields, "joints": "six"}, right),
        "joints-0": (fds, "protobuf", {"fields": fields, "joints": "0"}, right),
    }.items():
        corpus[name] = _foreign(folder / f"{name}.mcap", *args)
    return corpus


@pytest.fixture(scope="module")
def corpus(fuzz_dir):
    folder = fuzz_dir / "corpus"
    folder.mkdir()
    files = {}
    for name, data in log_corpus(folder).items():
        (folder / f"{name}.bad.mcap").write_bytes(data)
        files[name] = folder / f"{name}.bad.mcap"
    return folder / "good.mcap", files


def _strict_json(text: str):
    def refuse(name):
        raise AssertionError(f"{name} in the JSON")

    return json.loads(text, parse_constant=refuse)


def test_broken_logs_keep_the_contract_in_report_and_compare(corpus):
    good, files = corpus
    assert len(files) >= 100
    outcomes = {0: 0, 2: 0}
    for i, (name, path) in enumerate(sorted(files.items())):
        call = invoke("report", str(path), "--json", "-", cwd=path.parent)
        check_contract(call, name)
        outcomes[call.code] = outcomes.get(call.code, 0) + 1
        if call.code == 0:
            data = _strict_json(call.out)
            assert data["complete"] or call.err_lines, name  # a damaged log says so
        if i % 4 == 0:
            check_contract(invoke("report", str(path), cwd=path.parent), name)
            check_contract(invoke("compare", str(good), str(path), cwd=path.parent), name)
    assert outcomes[0] and outcomes[2]  # the corpus exercises both recovery and refusal


# --- broken sweep folders -----------------------------------------------------------------------------


def sweep_damage(folder: Path) -> dict[str, typing.Callable[[Path], None]]:
    def text(name, content):
        return lambda f: (f / name).write_text(content)

    def edit(name, change):
        return lambda f: (f / name).write_text(change((f / name).read_text()))

    return {
        "manifest-empty": text("sweep.yaml", ""),
        "manifest-list": text("sweep.yaml", "- 1\n- 2\n"),
        "manifest-cut": edit("sweep.yaml", lambda t: t[: len(t) // 2]),
        "manifest-joints-int": edit("sweep.yaml", lambda t: t.replace("joints:", "joints: 5\nold_joints:")),
        "manifest-params-text": edit("sweep.yaml", lambda t: t.replace("params: []", "params: seed")),
        "manifest-binary": lambda f: (f / "sweep.yaml").write_bytes(b"\xff\xfe\x00\x01"),
        "manifest-dir": lambda f: ((f / "sweep.yaml").unlink(), (f / "sweep.yaml").mkdir()),
        "table-missing": lambda f: (f / "results.csv").unlink(),
        "table-empty": text("results.csv", ""),
        "table-header-only": edit("results.csv", lambda t: t.splitlines()[0] + "\n"),
        "table-other-header": edit("results.csv", lambda t: "a,b,c\n" + t),
        "table-cut": edit("results.csv", lambda t: t[: len(t) - 7]),
        "table-nan": edit("results.csv", lambda t: t.replace("0.0", "nan")),
        "table-inf": edit("results.csv", lambda t: t.replace("0.0", "inf")),
        "table-words": edit("results.csv", lambda t: t.replace("0.0", "zero")),
        "table-seed-word": edit("results.csv", lambda t: t.replace(",e-e-nftsmc,ekf-eso,0,", ",e-e-nftsmc,ekf-eso,x,")),
        "table-duplicated": edit("results.csv", lambda t: t + "\n".join(t.splitlines()[1:]) + "\n"),
        "table-faulted": edit("results.csv", lambda t: t.replace("completed", "joint 1 [bold]fault")),
        "table-markup": edit("results.csv", lambda t: t.replace("e-e-nftsmc", "[red]x\x1b[2J")),
        "points-gone": lambda f: [p.unlink() for p in (f / "points").glob("*.yaml")],
    }


def test_broken_sweep_folders_keep_the_contract_in_the_sweep_report(fuzz_dir):
    import shutil

    base = fuzz_dir / "sweep-base"
    call = invoke("sweep", "-p", "sim", "--seeds", "3", "--duration", "0.02", "--set", "transient_s=0", "--no-logs",
                  "-j", "1", "--out", str(base), cwd=fuzz_dir)
    assert call.code == 0, call
    for name, damage in sweep_damage(base).items():
        folder = fuzz_dir / f"sweep-{name}"
        shutil.copytree(base, folder)
        damage(folder)
        for args in (("report", str(folder)), ("report", str(folder), "--json", "-")):
            call = invoke(*args, cwd=fuzz_dir)
            check_contract(call, name)
            if call.code == 0 and "--json" in args:
                _strict_json(call.out)


# --- interrupts at random moments -----------------------------------------------------------------

INTERRUPTED = ("hilctl: interrupted", "run stopped: interrupted (SIGINT)")


def test_ctrl_c_at_random_moments_of_a_simulated_run(tmp_path):
    """From the first moments (imports, kernels) to the run's end: exit 130 with one line and a whole
    log if there is one, or a completed run."""
    base, rng = interpreter_start_s(), random.Random(7)
    for i in range(5):
        folder = tmp_path / str(i)
        folder.mkdir()
        proc = start("run", "-p", "sim", "--duration", "3", cwd=folder)
        # A fixed sleep kept on purpose: the random moment is the stimulus under test, not a wait for a state.
        time.sleep(base * 1.5 + rng.uniform(0.0, 2.0))
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        where = f"try {i}: exit {proc.returncode}\n{err}"
        assert "Traceback" not in err and "Exception ignored" not in err, where
        logs = list((folder / "logs").glob("*.mcap")) if (folder / "logs").exists() else []
        if proc.returncode == 0:
            assert not err.strip() and "log:" in out and len(logs) == 1, where
        else:
            assert proc.returncode == 130 and err.splitlines() in ([line] for line in INTERRUPTED), where
        for log in logs:
            data = read_log(log)
            assert data.complete and [e["kind"] for e in data.events][-1] == "stop", where


MIT_ENABLE, MIT_DISABLE = bytes.fromhex("fffffffffffffffc"), bytes.fromhex("fffffffffffffffd")


def _sent(log: Path, data: bytes) -> set[int]:
    """IDs of the frames with these data bytes that the run sent."""
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        frames = [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/can/frames"])]
    return {fr["id"] for fr in frames if fr["dir"] == "tx" and bytes.fromhex(fr["data"]) == data}


# As tests/test_robustness.py runs the emulated arm: a rate a shared 2-core machine keeps, and a motor
# watchdog that never fires, so that every disable frame in the log is hilctl's own.
CAN_TEST_SETTINGS = ["rate_hz=100", "bus.reply_timeout_s=null", "safety.max_stale_cycles=10",
                     "driver.params.watchdog_s=10"]


@pytest.mark.wallclock
@pytest.mark.parametrize("min_bytes", [1, 100_000])
def test_ctrl_c_at_random_moments_of_an_emulated_can_run(tmp_path, min_bytes):
    """Once the run's log is there (just before the bring-up, or a chunk of cycles later; the emulated arm may
    be in this process or a child, either way the log appearing is what can be seen), Ctrl-C: exit 130, the
    run's one line, and, once any motor was sent its enable frame, a disable frame for every motor in the
    log's raw frames (an interrupt before the bring-up enables nothing)."""
    rng = random.Random(min_bytes)
    sets = [arg for setting in CAN_TEST_SETTINGS for arg in ("--set", setting)]
    proc = start("run", "-p", "canbus", "--emulate", "--yes", "--duration", "60", *sets, cwd=tmp_path)
    log = wait_for_log(proc, tmp_path / "logs", min_bytes, timeout=120)
    time.sleep(rng.uniform(0.0, 0.3))  # kept on purpose: the random moment past the log is the stimulus
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.splitlines() == ["run stopped: interrupted (SIGINT)"], (out, err)
    if _sent(log, MIT_ENABLE):
        assert _sent(log, MIT_DISABLE) == set(range(1, 7))
    data = read_log(log)
    assert data.complete and "interrupted" in [e for e in data.events if e["kind"] == "stop"][0]["reason"]


# --- started together -----------------------------------------------------------------------------


def test_two_runs_started_together_write_two_whole_logs(tmp_path):
    procs = [start("run", "-p", "sim", "--duration", "0.3", cwd=tmp_path) for _ in range(2)]
    for proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0 and not err.strip(), err
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 2 and all(read_log(p).complete and len(read_log(p).k) == 300 for p in logs)


def test_two_sweeps_started_together_on_one_folder(tmp_path):
    """One runs the points; the other is refused while it holds the folder (exit 2), or finds them done.
    Either way each point is in the table once and every log is whole."""
    args = ("sweep", "-p", "sim", "--seeds", "3", "--duration", "0.3", "-j", "1", "--out", "s")
    procs = [start(*args, cwd=tmp_path) for _ in range(2)]
    results = [(p.wait(timeout=180), *p.communicate()) for p in procs]
    codes = sorted(code for code, _, _ in results)
    assert codes in ([0, 0], [0, 2]), results
    for code, _out, err in results:
        assert "Traceback" not in err
        if code == 2:
            assert len(err.splitlines()) == 1 and "another sweep is running in this folder" in err, err
    rows = (tmp_path / "s" / "results.csv").read_text().splitlines()[1:]
    assert sorted(r.split(",")[0] for r in rows) == sorted({r.split(",")[0] for r in rows}) and len(rows) == 3
    assert all(read_log(p).complete for p in (tmp_path / "s" / "logs").glob("*.mcap"))
