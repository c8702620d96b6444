"""The live view (`hilctl run --live`): a real run served over the Foxglove WebSocket protocol, read by the
suite's own client (tests/foxglove_ws.py, not the SDK) and checked against the run's MCAP log; the
decimation and the hand-over on the control thread; the paced clock on a fake time source; bad input."""

from __future__ import annotations

import json
import queue
import re
import socket
from pathlib import Path

import numpy as np
import pytest
from cli_calls import Call, check_contract, hilctl, one_error_line, start
from foxglove_ws import free_port, open_session
from mcap.reader import make_reader
from test_clock import FakeTime

from hilctl.clock import PacedClock
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS, message_class
from hilctl.live import LiveLog, LiveServer, decimation, parse_address
from hilctl.log_format import CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC
from hilctl.log_reader import read_log

RATE_HZ, LIVE_RATE_HZ, DURATION_S = 1000, 250, 0.5
EVERY = RATE_HZ // LIVE_RATE_HZ


def _mcap_schemas(path: Path) -> dict[str, tuple]:
    """topic -> (message encoding, schema name, schema encoding, schema bytes) as the log has them."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    out = {}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        out[channel.topic] = (channel.message_encoding, schema.name, schema.encoding, schema.data)
    return out


@pytest.fixture(scope="module")
def served_run(tmp_path_factory):
    """A real `hilctl run --profile sim --live 127.0.0.1:PORT`, watched from before its first cycle
    (--live-wait) to the end, where the server closes the connection."""
    cwd = tmp_path_factory.mktemp("live")
    port = free_port()
    proc = start("run", "--profile", "sim", "--duration", str(DURATION_S), "--live", f"127.0.0.1:{port}",
                 "--live-rate", str(LIVE_RATE_HZ), "--live-wait", cwd=cwd)
    try:
        with open_session(f"ws://127.0.0.1:{port}", alive=lambda: proc.poll() is None) as session:
            session.read_advertised({CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC})
            advertised = {topic: dict(channel) for topic, channel in session.channels.items()}
            session.subscribe(CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC)
            received = session.messages_until_closed()
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    check_contract(Call(proc.returncode, out, err), "hilctl run --live")
    assert proc.returncode == 0, err
    log_path = cwd / re.search(r"log: (\S+\.mcap)", out).group(1)
    return {"session": session, "advertised": advertised, "received": received, "log": read_log(log_path),
            "log_path": log_path, "out": out}


def test_the_advertised_channels_are_the_logs_topics_with_its_schemas(served_run):
    advertised, in_log = served_run["advertised"], _mcap_schemas(served_run["log_path"])
    assert set(advertised) == set(in_log) == {CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC}
    session = served_run["session"]
    for topic, (encoding, schema_name, schema_encoding, data) in in_log.items():
        channel = advertised[topic]
        assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == (
            encoding, schema_name, schema_encoding), topic
        assert session.schema_bytes(topic) == data, topic


def test_the_cycles_received_are_every_nth_logged_cycle_exactly(served_run):
    """Decoded generically with the advertised schema (google.protobuf, not hilctl's layout), each message is
    the logged cycle of the same k, bit for bit; one cycle in EVERY, from the first to the last."""
    cls = message_class(served_run["session"].schema_bytes(CYCLE_TOPIC))
    log, received = served_run["log"], served_run["received"][CYCLE_TOPIC]
    assert len(log.k) == round(DURATION_S * RATE_HZ)
    decoded = [cls.FromString(m.payload) for m in received]
    ks = np.array([m.k for m in decoded])
    np.testing.assert_array_equal(ks, np.arange(0, len(log.k), EVERY))
    for m in decoded:
        i = int(np.searchsorted(log.k, m.k))
        assert log.k[i] == m.k and m.t == log.t[i]
        for name in CYCLE_FIELDS + TRUTH_FIELDS:
            np.testing.assert_array_equal(np.array(getattr(m, name)), log.fields[name][i], err_msg=name)
    # Timestamps are the log's: its start plus t, so their differences are those of t, to the nanosecond.
    stamps = np.array([m.timestamp for m in received], np.int64)
    np.testing.assert_array_equal(stamps - stamps[0], np.rint(np.array([m.t for m in decoded]) * 1e9).astype(np.int64)
                                  - round(decoded[0].t * 1e9))


def test_events_and_timing_reach_the_viewer_as_logged(served_run):
    log, received = served_run["log"], served_run["received"]
    events = [json.loads(m.payload) for m in received[EVENT_TOPIC]]
    assert events == log.events and [e["kind"] for e in events][0] == "start"
    assert events[-1]["kind"] == "stop" and events[-1]["reason"] == "completed"
    timing = [json.loads(m.payload) for m in received[TIMING_TOPIC]]
    assert [row["k"] for row in timing] == list(range(0, len(log.k), EVERY))  # the record of each cycle sent
    for row in timing:
        assert row["lateness"] == log.timing["lateness"][row["k"]] and row["missed"] == log.timing["missed"][row["k"]]


def test_the_run_says_where_to_connect(served_run):
    assert "live view: ws://127.0.0.1:" in served_run["out"] and f"{LIVE_RATE_HZ} cycles/s" in served_run["out"]


class _Log:
    """What LiveLog wraps: the calls, in order."""

    fields = CYCLE_FIELDS
    failed = None
    start_ns = 1_000_000_000

    def __init__(self):
        self.calls = []

    def write_cycle(self, k, t, values):
        self.calls.append(("cycle", k))

    def event(self, t, kind, reason="", detail=""):
        self.calls.append(("event", kind))

    def record(self, topic, t, payload):
        self.calls.append((topic, payload["k"]))


class _Server:
    """LiveServer's hand-over (its queue and publish), without a server."""

    publish = LiveServer.publish

    def __init__(self, every):
        self._queue, self.every = queue.SimpleQueue(), every


def _drain(q):
    out = []
    while not q.empty():
        out.append(q.get())
    return out


def test_the_control_thread_hands_over_one_cycle_in_n_and_logs_every_one():
    log, server = _Log(), _Server(every=3)
    live = LiveLog(log, server)
    row = np.zeros((len(CYCLE_FIELDS), 6))
    for k in range(10):
        row[:] = k
        live.write_cycle(k, k * 1e-3, row)
        live.record(TIMING_TOPIC, k * 1e-3, {"k": k})
    live.event(0.01, "stop", "completed")
    assert log.calls == [c for k in range(10) for c in (("cycle", k), (TIMING_TOPIC, k))] + [("event", "stop")]
    items = _drain(server._queue)
    cycles = [item for item in items if item[0] is None]
    assert [c[2] for c in cycles] == [0, 3, 6, 9]
    assert all(np.all(c[4] == c[2]) for c in cycles)  # a copy: the loop's buffer was overwritten since
    assert [c[1:4] for c in cycles] == [(log.start_ns, k, k * 1e-3) for k in (0, 3, 6, 9)]
    stamps = [item[1] for item in items if item[0] == TIMING_TOPIC]
    assert stamps == [log.start_ns + k * 1_000_000 for k in (0, 3, 6, 9)]
    assert [item[2]["k"] for item in items if item[0] == TIMING_TOPIC] == [0, 3, 6, 9]
    assert [item[2]["kind"] for item in items if item[0] == EVENT_TOPIC] == ["stop"]


def test_decimation_is_the_rate_over_the_one_asked_for():
    assert decimation(1000, 100) == 10 and decimation(1000, 300) == 3 and decimation(400, 1000) == 1


@pytest.mark.parametrize(("text", "expected"), [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                                ("[::1]:8765", ("::1", 8765)), ("localhost:1", ("localhost", 1))])
def test_addresses(text, expected):
    assert parse_address(text) == expected


def test_the_paced_clock_keeps_the_wall_clocks_pace_and_never_skips_a_cycle():
    dt = 0.001
    fake = FakeTime()
    clock = PacedClock(dt, lead_s=0.0, time_source=fake)
    clock.start()
    fake.work(0.0004)
    clock.wait_next()
    assert clock.k == 1 and fake.t == pytest.approx(clock.t0 + dt, abs=1e-6) and clock.missed == 0
    fake.work(0.0035)  # 3.5 periods of work: late by 2.5 periods
    clock.wait_next()
    assert clock.k == 2 and clock.now() == 2 * dt  # simulated time goes on one step at a time
    assert clock.missed_now == 2 and clock.missed == 2
    # The pace slipped by the periods lost: the next deadline is a period after the late start, no burst.
    fake.work(0.0002)
    clock.wait_next()
    assert clock.k == 3 and clock.missed_now == 0 and fake.t == pytest.approx(clock.t0 + (3 + 2) * dt, abs=1e-6)


@pytest.mark.parametrize(("args", "parts"), [
    (["--live", "x"], ["--live 'x'", "port must be a number"]),
    (["--live", "127.0.0.1:70000"], ["port 70000 is outside"]),
    (["--live", ":8765"], ["no host"]),
    (["--live", "8765", "--live-rate", "0"], ["--live-rate 0", "positive"]),
    (["--live-wait"], ["--live-wait needs --live"]),
    (["--live-rate", "10", "--no-pace"], ["--live-rate, --no-pace need --live"]),
])
def test_bad_live_options_are_one_line(tmp_path, args, parts):
    one_error_line(hilctl("run", "--duration", "0.01", *args, cwd=tmp_path), *parts)
    assert not (tmp_path / "logs").exists()


def test_a_port_in_use_is_one_line_and_no_run(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        call = hilctl("run", "--duration", "0.01", "--live", f"127.0.0.1:{port}", cwd=tmp_path)
    one_error_line(call, f"--live 127.0.0.1:{port}", "cannot serve the live view", "in use")
    assert not list((tmp_path / "logs").glob("*.mcap"))


def test_run_help_documents_the_live_options(tmp_path):
    out = hilctl("run", "--help", cwd=tmp_path).out
    for option in ("--live", "--live-rate", "--live-wait", "--no-pace"):
        assert option in out


def _layout_module():
    import importlib.util

    path = Path(__file__).parents[1] / "docs" / "foxglove" / "make_layout.py"
    spec = importlib.util.spec_from_file_location("make_layout", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _leaves(node) -> list[str]:
    return [node] if isinstance(node, str) else _leaves(node["first"]) + _leaves(node["second"])


def test_the_shipped_layout_is_what_its_script_writes_and_plots_fields_that_exist(served_run):
    """Every panel is placed once; every series names a topic the live view advertises and a field its schema
    has (a joint index below the run's joints): a renamed field would leave a panel silently empty."""
    from hilctl.cycle_codec import ARRAY_FIELDS
    from hilctl.log_format import EVENT_SCHEMA, TIMING_SCHEMA

    module = _layout_module()
    assert module.OUT.read_text(encoding="utf-8") == module.text(), "run docs/foxglove/make_layout.py"
    layout = json.loads(module.OUT.read_text(encoding="utf-8"))
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])
    joints = served_run["log"].fields["e"].shape[1]
    fields = {CYCLE_TOPIC: set(ARRAY_FIELDS) | {"k", "t"},
              TIMING_TOPIC: set(json.loads(TIMING_SCHEMA)["properties"]),
              EVENT_TOPIC: set(json.loads(EVENT_SCHEMA)["properties"])}
    paths = [p["value"] for c in layout["configById"].values() for p in c.get("paths", [])]
    paths += [c["topicPath"] for c in layout["configById"].values() if "topicPath" in c]
    assert paths
    for path in paths:
        m = re.fullmatch(r"(/hil/[a-z]+)(?:\.(\w+)(?:\[(\d+)\])?)?", path)
        assert m and m.group(1) in served_run["advertised"], path
        if m.group(2):
            assert m.group(2) in fields[m.group(1)], path
        if m.group(3):
            assert int(m.group(3)) < joints, path
    for field in ("e", "tau_applied", "d_hat", "d_true"):
        assert {f"/hil/cycle.{field}[{j}]" for j in range(6)} <= set(paths), field


def test_a_viewer_that_never_reads_holds_nothing_up(tmp_path):
    """A viewer subscribed to every cycle that reads nothing until the run is over, through a small
    receive buffer: the run goes on to the end and logs every cycle, and what the viewer finds afterwards
    is less than was sent (the SDK dropped that viewer's oldest messages rather than wait)."""
    port = free_port()
    seconds = 15  # 15,000 messages of ≈ 0.8 kB: more than the SDK's backlog and the sockets' buffers hold
    proc = start("run", "--duration", str(seconds), "--live", f"127.0.0.1:{port}", "--live-rate", "1000",
                 "--no-pace", "--live-wait", cwd=tmp_path)
    try:
        with open_session(f"ws://127.0.0.1:{port}", alive=lambda: proc.poll() is None, rcvbuf=64 * 1024) as session:
            session.read_advertised({CYCLE_TOPIC})
            session.subscribe(CYCLE_TOPIC)
            out, err = proc.communicate(timeout=600)  # nothing read meanwhile
            received = session.messages_until_closed()[CYCLE_TOPIC]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    check_contract(Call(proc.returncode, out, err), "a viewer that never reads")
    assert proc.returncode == 0
    log = read_log(tmp_path / re.search(r"log: (\S+\.mcap)", out).group(1))
    assert len(log.k) == seconds * RATE_HZ and log.complete
    assert len(received) < len(log.k)


def test_ctrl_c_while_waiting_for_a_viewer_ends_the_command_in_one_line(tmp_path):
    import signal

    proc = start("run", "--duration", "1", "--live", f"127.0.0.1:{free_port()}", "--live-wait", cwd=tmp_path)
    try:
        for line in proc.stdout:  # readiness: the line that says it waits
            if "waiting for a viewer" in line:
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert err.strip() == "hilctl: interrupted" and "Traceback" not in out + err
    assert not list((tmp_path / "logs").glob("*.mcap"))  # no run started


def test_a_can_run_serves_its_timing_and_frames_too(tmp_path):
    """The CAN path in lockstep with the emulated arm (the same on any machine), served in-process, a viewer
    in a thread: /hil/timing and /can/frames are advertised with the log's schemas; for each cycle sent,
    the twelve frames of the next exchange (six commands, six replies), each one as logged, in the log's
    order. Timing records come from real-time clocks only: the paced simulation above checks them."""
    import threading

    import orjson

    from hilctl.experiment import Experiment
    from hilctl.live import LiveServer
    from hilctl.log_format import FRAMES_TOPIC
    from hilctl.profile import load_profile

    exp = Experiment(load_profile("canbus", [f"log.dir={tmp_path}", "duration_s=0.2"]), "e-e-nftsmc",
                     emulate="lockstep")
    server = LiveServer("127.0.0.1", 0, exp.log_fields, exp.robot.n, exp.extra_topics, every=4)
    seen = {}

    def viewer():
        with open_session(server.url, alive=lambda: True) as session:
            session.read_advertised({CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC, FRAMES_TOPIC})
            seen["advertised"] = dict(session.channels)
            session.subscribe(*session.channels)
            seen["received"] = session.messages_until_closed()

    thread = threading.Thread(target=viewer)
    thread.start()
    try:
        server.wait_for_viewer()
        exp.live = server
        result = exp.run()
    finally:
        server.close()
        thread.join()
    assert not result.outcome.fault, result.outcome.reason
    assert set(seen["advertised"]) == set(_mcap_schemas(result.log_path)) == {CYCLE_TOPIC, EVENT_TOPIC, TIMING_TOPIC,
                                                                             FRAMES_TOPIC}
    received = seen["received"]
    sent = list(range(0, result.outcome.cycles, 4))
    assert not received[TIMING_TOPIC] and not read_log(result.log_path).timing  # a stepped clock: nothing timed
    frames = [orjson.loads(m.payload) for m in received[FRAMES_TOPIC]]
    assert len(frames) == 12 * len(sent)
    with open(result.log_path, "rb") as f:
        logged = [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[FRAMES_TOPIC])]
    it = iter(logged)
    assert all(frame in it for frame in frames)  # a subsequence of the log's frames


@pytest.mark.parametrize("n_joints", [1, 6, 15])
def test_one_at_a_time_is_the_blocks_encoding(n_joints):
    """The sender encodes a few cycles one by one, more as a block: the same bytes either way, for any k
    (negative, the largest), t and values (NaN, infinities, negative zero)."""
    from hilctl.cycle_codec import CycleLayout

    layout = CycleLayout(CYCLE_FIELDS + TRUTH_FIELDS, n_joints)
    rng = np.random.default_rng(n_joints)
    values = rng.standard_normal((4, len(CYCLE_FIELDS + TRUTH_FIELDS), n_joints))
    values[1, 0, 0], values[2, -1, -1], values[3, 3, 0] = np.nan, -np.inf, -0.0
    k, t = np.array([0, -1, 2**63 - 1, 123456]), np.array([0.0, -0.5, np.inf, 1e-9])
    block = layout.encode_block(k, t, values)
    assert [layout.encode_one(int(k[i]), float(t[i]), values[i]) for i in range(4)] == [b.tobytes() for b in block]


def test_the_paced_clock_sleeps_only_once_it_is_more_than_its_lead_ahead():
    """With a 2.5 ms lead, cycles of 0.4 ms in 1 ms periods run back to back until the loop is more than
    2.5 ms ahead, then it sleeps to that cycle's deadline: never more than the lead ahead, and no period lost."""
    dt, lead = 0.001, 0.0025
    fake = FakeTime()
    clock = PacedClock(dt, lead_s=lead, time_source=fake)
    clock.start()
    for _ in range(20):
        fake.work(0.0004)
        clock.wait_next()
        ahead = clock.t0 + clock.k * dt - fake.t
        assert -1e-6 <= ahead <= lead + 1e-6 and clock.missed == 0
    assert 0 < len(fake.sleeps) < 20  # some cycles ran without a sleep
    assert all(s > lead for s in fake.sleeps)


def test_bare_live_means_the_default_address_and_only_loopback_goes_unremarked():
    from hilctl.cli import _bare_live_default
    from hilctl.live import is_loopback

    assert _bare_live_default(["run", "--live"]) == ["run", "--live=127.0.0.1:8765"]
    assert _bare_live_default(["run", "--live", "-p", "sim"]) == ["run", "--live=127.0.0.1:8765", "-p", "sim"]
    assert _bare_live_default(["run", "--live", "9000"]) == ["run", "--live", "9000"]
    assert [is_loopback(h) for h in ("127.0.0.1", "127.0.0.2", "::1", "localhost")] == [True] * 4
    assert [is_loopback(h) for h in ("0.0.0.0", "::", "192.168.1.5", "arm-host")] == [False] * 4


def test_monitor_serves_its_readings_live_as_it_logs_them(tmp_path):
    """`hilctl monitor --live --log` against the emulated arm: the viewer sees /monitor/joints advertised with
    the log's schema, and every reading it receives is one the log holds (same time, same values), up to
    the stop event, when the server closes the connection."""
    from hilctl.log_format import MONITOR_SCHEMA, MONITOR_TOPIC

    port = free_port()
    proc = start("monitor", "-p", "canbus", "--emulate", "--interface", "virtual", "--duration", "2", "--log",
                 "--live", f"127.0.0.1:{port}", "--set", f"log.dir={tmp_path}", cwd=tmp_path)
    try:
        with open_session(f"ws://127.0.0.1:{port}", alive=lambda: proc.poll() is None) as session:
            session.read_advertised({MONITOR_TOPIC, EVENT_TOPIC})
            assert CYCLE_TOPIC not in session.channels  # a monitor runs no cycle
            assert json.loads(session.schema_bytes(MONITOR_TOPIC)) == json.loads(MONITOR_SCHEMA)
            session.subscribe(MONITOR_TOPIC, EVENT_TOPIC)
            received = session.messages_until_closed()
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    check_contract(Call(proc.returncode, out, err), "hilctl monitor --live")
    assert proc.returncode == 0, err
    assert f"live view: ws://127.0.0.1:{port}" in out
    log_path = Path(re.search(r"log: (\S+\.mcap)", out).group(1))
    with open(log_path, "rb") as f:
        logged = {json.loads(m.data)["t"]: (m.log_time, json.loads(m.data))
                  for _, _, m in make_reader(f).iter_messages(topics=[MONITOR_TOPIC])}
    live = [json.loads(r.payload) for r in received[MONITOR_TOPIC]]
    assert len(live) >= 5 and all(len(sample["q"]) == 6 and None not in sample["q"] for sample in live)
    for r, sample in zip(received[MONITOR_TOPIC], live, strict=True):
        assert logged[sample["t"]] == (r.timestamp, sample)
    events = [json.loads(r.payload) for r in received[EVENT_TOPIC]]
    assert events[-1]["kind"] == "stop" and events[-1]["reason"] == "completed"
