"""The CAN path over a real Linux SocketCAN bus, vcan0: `hilctl emulate` and `hilctl run` in separate
processes connected only through the kernel, python-can's `socketcan` interface on both sides.

These run where vcan0 is up (a kernel with CAN: `pytest -m vcan`), and skip elsewhere with the reason.
`tests/vm/run-vcan-tests` runs them in either case: here when vcan0 is up, otherwise inside a small
QEMU VM booted with Debian's kernel, which has vcan (it sets HILCTL_REQUIRE_VCAN, so that nothing skips
there unnoticed).

Each `hilctl` command is a process of its own, forked from this one after it imported hilctl and loaded
the kernels (tests/forked_hilctl.py): it runs hilctl's own main() with its arguments, environment and
pipes, as the console script does, minus a fresh interpreter's start, which in the VM took most of a minute
a command (modules read over the emulated machine's 9p file system, LLVM started for the kernels).

Nothing here judges real-time performance. Inside the VM (software emulation) Python runs about 14×
slower than on the host, and the host itself may be slow or busy, so every run uses a loop this machine
sustains, derived from its speed when the module loads (GUEST_CYCLE_S, the time one reference cycle of
Python work takes here): the period is 38 such cycles, at most 10 Hz, at least 1 Hz (the VM on the
development machine: 2.6 ms, so 10 Hz, where 10 Hz held with a wide margin; 19× the host's 0.14 ms); the
replies are awaited for 80 % of the period and the motors' CAN timeout is 5 periods.

The controller's gains follow the period so that each, times the period, is what it is at 10 Hz, where the
profiles' own ε = 0.5, Φ = 0.05 and ω0 = 40 are kept: the surface's p3 = 3·dt, the reaching law's k = 0.2/dt
and ε = 0.05/dt, the observer's ω0 = 4/dt. Near s = 0 the law is then a PD whose derivative gain times dt
is 1.5 at every rate, so a slower guest changes how well the arm tracks, not whether the sampled loop is
stable. (A schedule that scaled p3 and k only left the boundary layer's slope ε/Φ at 10/s: at 3.4 Hz, the
rate of a CI machine's VM, that gain times dt is 3.5, and every run ended on a velocity limit with the
shoulder swinging in a two-period oscillation; measured on the host at 3.4 and 4.5 Hz, and in CI.) At 10 Hz
the light wrists limit-cycle (their torque is a few steps of the motors' 12-bit code): peaks of 0.25 rad
were measured at 9 Hz, so the tracking-error fault sits at 0.5 rad, not the profiles' 0.2 rad, and
TRACKING = 10 Hz / RATE_HZ widens it further below. Tracking is asserted at 10 Hz only: below it the loop
tracks worse, faster than the rate falls (measured RMS after the blend, on the host with the arm in its own
process: joints 1–3 at 0.02–0.04 rad at 8 Hz, up to 0.095 rad at 5 Hz, 0.07–0.14 rad at 3.4 Hz and
below; the wrists 0.07–0.14 rad at every rate under 10 Hz, against 0.106 rad for an arm standing still).
These tests are there for the frames, filters, kills and queues; tracking is lockstep's, on the host.

The emulated arm integrates at 100 Hz (it could not keep 1 kHz there) and starts hanging down, in its
stable equilibrium: a cold first cycle in the VM comes a few hundred ms late, and an arm held out against
gravity would sag past the supervision's 0.2 rad before the loop caught it. Tracking at the profile's own
rate is asserted on the host (tests/test_can.py).
"""

from __future__ import annotations

import os
import re
import select
import signal
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import can
import mcap.reader
import numpy as np
import orjson
import pytest
from forked_hilctl import Forked, warm_up

from hilctl import driver as drivers
from hilctl.canrun import can_interfaces_available, make_driver
from hilctl.log_reader import read_log
from hilctl.plants.can import RECEIVE_BUFFER_BYTES, open_bus
from hilctl.profile import load_profile

VCAN = "vcan0"
RUNNER = "tests/vm/run-vcan-tests"
REQUIRED = bool(os.environ.get("HILCTL_REQUIRE_VCAN"))



def reference_cycle_s() -> float:
    """Median time of one reference cycle of the Python work a CAN cycle does on both sides: six MIT
    commands encoded and answered by the emulated motors, the six replies decoded."""
    from hilctl.builders import load_robot

    lp = load_profile("canbus")
    info = drivers.load("mit")
    host, device = info.driver(dict(lp.profile.driver.params), 6), info.device(dict(lp.profile.driver.params), 6)

    class Arm:  # what the emulated motors ask of the arm, at no cost
        def state(self, j):
            return 0.1, 0.0, 0.0

        def set_torque(self, j, tau):
            pass

        set_enabled = set_torque

        def enabled(self, j):
            return True

        def fault(self, j):
            return None

    load_robot(lp)  # imports and caches out of the way
    arm, tau, times = Arm(), np.zeros(6), []
    for _ in range(40):
        started = time.perf_counter()
        for frame in host.cycle(tau).frames:
            for reply in device.handle(frame, arm):
                host.decode(reply)
        times.append(time.perf_counter() - started)
    return float(np.median(times))


GUEST_CYCLE_S = reference_cycle_s()
RATE_HZ = min(10.0, max(1.0, round(1.0 / (38 * GUEST_CYCLE_S), 1)))
DT = 1.0 / RATE_HZ
TRACKING = 10.0 / RATE_HZ
MIN_TRACKING_HZ = 10.0  # below, tracking is not asserted (see the module's note)
WATCHDOG_S = 5 * DT  # the motors' own, which the run sets
SLOW_LOOP = (f"rate_hz={RATE_HZ}", f"bus.reply_timeout_s={0.8 * DT:.4f}", f"controller.surface.p3={3 * DT:.4f}",
             f"controller.reaching.k={0.2 / DT:.4f}", f"controller.reaching.epsilon={0.05 / DT:.4f}",
             f"observer.kalman.omega0={4 / DT:.4f}", f"safety.max_tracking_error={0.5 * TRACKING:.3f}",
             f"driver.params.watchdog_s={WATCHDOG_S:.4f}")
# Bring-up is not paced by the loop: each driver waits for the motors' answers with a timeout of its own
# (Damiao/MIT replies 0.25 s, a CiA 402 state-machine step 0.5 s by default). Under a one-core quota the VM
# ran at 2.5 Hz and an emulated arm took longer than those to answer its first enables (MIT joints 5-6
# silent after 0.25 s, a CiA 402 drive still READY TO SWITCH ON after 0.5 s): 5 periods, at least 0.5 s.
BRING_UP_S = max(0.5, 5 * DT)
BRING_UP = {"mit": f"driver.params.reply_timeout_s={BRING_UP_S:.3f}",
            "cia402": f"driver.params.step_timeout_s={BRING_UP_S:.3f}"}
SLOW_ARM = ("emulator.physics_rate_hz=100", "plant.q0=[0, 1.5708, 0, -1.5708, 0, 0]")
BLEND_S = 2.0  # the profiles' trajectory.blend_s: from the measured pose into the reference
DISABLE = bytes.fromhex("fffffffffffffffd")
CW_SHUTDOWN, NMT_PRE_OPERATIONAL = 0x06, 0x80

CYCLE_REPLIES = {"canbus": set(range(0x11, 0x17)), "canbus-cia402": set(range(0x181, 0x187))}  # MST_IDs, TPDO1s

# Frames neither side may receive: IDs of no one's, and extended frames whose 29-bit ID equals an
# 11-bit ID of the arm (a filter that ignores the frame format would let them through).
FOREIGN = [(0x321, False), (0x7F0, False), (0x11, True), (0x181, True), (0x601, True)]


def _vcan_missing() -> str | None:
    if not can_interfaces_available():
        return f"no AF_CAN on this kernel (CONFIG_CAN unset): {RUNNER} runs these tests in a VM whose kernel has vcan"
    flags = Path(f"/sys/class/net/{VCAN}/flags")
    if not flags.exists() or not int(flags.read_text(), 16) & 0x1:  # IFF_UP
        return (f"no {VCAN} up (sudo modprobe vcan && sudo ip link add dev {VCAN} type vcan && "
                f"sudo ip link set up {VCAN}), or run {RUNNER}")
    return None


def need(reason: str | None) -> None:
    """Skip for a missing precondition, except where the suite must run in full (the VM): fail there."""
    if reason is not None:
        (pytest.fail if REQUIRED else pytest.skip)(reason)


pytestmark = pytest.mark.vcan


@pytest.fixture(autouse=True)
def _vcan0():
    need(_vcan_missing())


def needs_net_admin() -> None:
    need(None if os.geteuid() == 0 else "needs root (CAP_NET_ADMIN): the test reshapes vcan0's transmit queue")


def _env() -> dict:
    # Unbuffered, so that the emulator's ready line arrives at once; wide, so that rich wraps nothing.
    return {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "250", "NO_COLOR": "1", "TERM": "dumb"}


def hilctl(*args: str) -> Forked:
    """A hilctl command in a process of its own, forked from this one with hilctl loaded (forked_hilctl:
    in the VM a fresh interpreter takes most of a minute to start)."""
    warm_up(("canbus", "canbus-cia402", "canbus-fd"))
    return Forked(list(args), _env())


class Emulator:
    """`hilctl emulate` in a process of its own, ready once it says it is serving."""

    def __init__(self, profile: str, *overrides: str):
        sets = [a for o in (*SLOW_ARM, *overrides) for a in ("--set", o)]
        self.proc = hilctl("emulate", "-p", profile, "--interface", "socketcan", "--channel", VCAN, *sets)
        self.output = ""
        deadline = time.monotonic() + 180  # a cold start in the VM takes 10-20 s
        while "emulating" not in self.output:
            ready, _, _ = select.select([self.proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
            line = self.proc.stdout.readline() if ready else ""
            if not line:
                self.proc.kill()
                _, err = self.proc.communicate()
                raise AssertionError(f"hilctl emulate did not start (exit {self.proc.returncode}): {self.output}{err}")
            self.output += line

    def wait_for(self, pattern: str, count: int, timeout: float = 180) -> list:
        """Read its output (unbuffered: a line in a reader's buffer would never wake select) until `pattern`
        has matched `count` times; the matches."""
        deadline, fd = time.monotonic() + timeout, self.proc.stdout.fileno()
        while len(re.findall(pattern, self.output)) < count:
            ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            chunk = os.read(fd, 65536).decode() if ready else ""
            assert chunk, f"{len(re.findall(pattern, self.output))} of {count} {pattern!r} in:\n{self.output}"
            self.output += chunk
        return re.findall(pattern, self.output)

    def stop(self) -> tuple[int, int]:
        """Ctrl-C; returns the (handled frames, errors) it reports on the way out."""
        self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=60)
        self.output += out
        assert self.proc.returncode == 0 and "Traceback" not in err, f"{self.output}\n{err}"
        found = re.search(r"stopped; handled (\d+) frames, (\d+) errors", self.output)
        assert found, self.output
        return int(found[1]), int(found[2])

    def kill(self) -> None:
        if self.proc.returncode is None:
            self.proc.kill()
            self.proc.communicate()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc) -> None:
        self.kill()  # a no-op after stop(); on a failed test, nothing is left serving on vcan0


def start_run(profile: str, log_dir: Path, duration: float) -> Forked:
    bring_up = BRING_UP[load_profile(profile).profile.driver.name]
    sets = [a for o in (*SLOW_LOOP, bring_up, f"log.dir={log_dir}") for a in ("--set", o)]
    return hilctl("run", "-p", profile, "--interface", "socketcan", "--channel", VCAN, "--yes", "--duration",
                  str(duration), *sets)


def finish(run: Forked, timeout: float = 300) -> tuple[str, str]:
    try:
        return run.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        run.kill()
        out, err = run.communicate()
        raise AssertionError(f"hilctl run did not finish in {timeout} s\n{out}\n{err}") from None


def wait_for_log(log_dir: Path, run: Forked, timeout: float = 180) -> Path:
    """The run's log: it exists once the bus is open, its filters set, and the preflight passed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = list(log_dir.glob("*.mcap"))
        if found:
            return found[0]
        if run.poll() is not None:
            raise AssertionError(f"hilctl run ended before its log appeared\n{run.communicate()}")
        time.sleep(0.1)
    raise AssertionError(f"no log in {log_dir} after {timeout} s")


def wait_for_frames(ids: set[int], count: int, run: Forked, timeout: float = 180) -> None:
    """Until `count` frames with these IDs have passed on vcan0 (seen from a socket of the test's own)."""
    bus = can.Bus(interface="socketcan", channel=VCAN, ignore_config=True,
                  can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
    try:
        seen, deadline = 0, time.monotonic() + timeout
        while seen < count:
            if run.poll() is not None:  # say why: a run that ends early is the failure to look at
                raise AssertionError(f"{seen} of {count} frames, run ended (exit {run.returncode}): "
                                     f"{run.stderr.read().strip()[-2000:]}")
            assert time.monotonic() < deadline, f"{seen} of {count} frames after {timeout} s"
            seen += bus.recv(timeout=0.5) is not None
    finally:
        bus.shutdown()


def frames(path: Path) -> list[dict]:
    """/can/frames in the order they were sent and received. Not by time: the frames of the bring-up are
    stamped from the bus's opening, those of the run from the loop's start (CanPlant.start)."""
    with open(path, "rb") as f:
        messages = mcap.reader.make_reader(f).iter_messages(topics=["/can/frames"], log_time_order=False)
        return [orjson.loads(m.data) for _, _, m in messages]


def reply_counts(log) -> dict[str, int]:
    """The run's `replies` event as numbers: expected, missing, late, malformed, foreign, send retries."""
    detail = next(e["detail"] for e in log.events if e["reason"] == "replies")
    return {k: int(v) for k, v in re.findall(r"([a-z ]+?) (\d+)(?:, |$)", detail)}


def ids_of(filters: list[dict]) -> set[int]:
    return {f["can_id"] for f in filters}


class Noise(threading.Thread):
    """Sends the FOREIGN frames round robin every 40 ms, from a socket of its own, until stopped (more
    often would load the VM enough to slow the processes under test)."""

    def __init__(self):
        super().__init__(daemon=True)
        self.bus = can.Bus(interface="socketcan", channel=VCAN, ignore_config=True)
        self.sent = 0
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(0.04):
            aid, ext = FOREIGN[self.sent % len(FOREIGN)]
            self.bus.send(can.Message(arbitration_id=aid, is_extended_id=ext, data=b"\x55" * 8))
            self.sent += 1

    def __enter__(self) -> Noise:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self._halt.set()
        self.join()
        self.bus.shutdown()


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402", "canbus-fd"])
def test_emulate_and_run_in_two_processes_over_vcan0(tmp_path, profile):
    """8 s at RATE_HZ (10 Hz at most) between two processes, with foreign frames on the bus throughout: the
    run completes, every period is a logged cycle or a counted skip, the arm swings with the ±0.15 rad
    reference and follows it (at 10 Hz, RMS error after the blend under 40 mrad on joints 1–3 and 100 mrad
    on the wrists; measured in the VM over 6 runs 7–17 and 23–49 mrad: at 10 Hz the light wrists
    limit-cycle, 14–19 mrad even on the simulated plant without a bus; slower, see the module's note), the
    client received nothing but its arm's replies, and the emulator answered everything it received
    without an error. canbus-fd: vcan0 is FD-capable (MTU 72), and every frame both ways is an FD frame
    with the bit-rate switch; the classic profiles' frames stay classic on it."""
    duration = 8.0
    host = make_driver(load_profile(profile), 6)
    with Emulator(profile) as emulator:
        run = start_run(profile, tmp_path, duration)
        wait_for_log(tmp_path, run)
        with Noise() as noise:
            out, err = finish(run)
        handled, errors = emulator.stop()
    assert run.returncode == 0 and "Traceback" not in err, f"{out}\n{err}"
    assert noise.sent > 50

    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert log.complete and not [e for e in log.events if e["reason"] == "dropped"]
    assert [(e["kind"], e["reason"]) for e in log.events if e["kind"] != "info"] == [
        ("start", "run started"), ("stop", "completed")]
    missed = int(np.sum(log.timing["missed"]))
    assert len(log.k) + missed == log.k[-1] + 1 and log.k[-1] < duration * RATE_HZ

    e = log.fields["q_des"] - log.fields["q_meas"]
    rms_after = np.sqrt(np.mean(e[log.t >= BLEND_S] ** 2, axis=0))
    if RATE_HZ >= MIN_TRACKING_HZ:  # slower, the loop tracks worse: the CAN path only
        assert np.all(rms_after < [0.04, 0.04, 0.04, 0.1, 0.1, 0.1]), rms_after
        assert np.all(np.ptp(log.fields["q_meas"], axis=0) > 0.2)  # it moved with the reference

    logged = frames(path)
    rx = [f for f in logged if f["dir"] == "rx"]
    assert {f["id"] for f in rx} <= ids_of(host.reply_filters()) and not any(f["extended"] for f in rx)
    fd = profile == "canbus-fd"
    assert {(f["fd"], f["brs"]) for f in logged} == {(fd, fd)}
    counts = reply_counts(log)  # "foreign" counts CANopen's SDO answers and heartbeats: not asserted
    assert counts["malformed"] == 0
    assert counts["missing"] <= 0.05 * counts["expected"], counts
    tx = [f for f in logged if f["dir"] == "tx"]
    assert len(tx) >= len(log.k) * len(host.cycle(np.zeros(6)).frames)
    assert errors == 0 and handled >= len(tx)


def test_vcan0_is_fd_capable():
    """The suite's vcan0 carries FD frames (MTU 72): the FD case runs here, not only the classic one."""
    assert int(Path(f"/sys/class/net/{VCAN}/mtu").read_text()) == 72


# Motors answering in the other format, their bit-rate register already naming the bus's rate (a Damiao's
# new register 35 takes effect only once stored and powered again), so the configuration lock passes.
OTHER_FORMAT = {"canbus-fd": ["emulator.fd=false", "emulator.motor_config.can_br=9"],
                "canbus": ["emulator.fd=true", "emulator.motor_config.can_br=4"]}


# One direction here: a classic bus's socket seeing the FD frames of a motor set for FD is what only
# SocketCAN shows (hilctl opens its sockets FD-enabled); both directions run across processes on any
# machine over hilctl-unix (tests/test_canfd.py), and a VM test costs a minute.
@pytest.mark.parametrize("profile, words", [
    ("canbus", "answered in a CAN FD frame"),
])
def test_a_motor_in_the_other_frame_format_is_named_over_vcan0(tmp_path, profile, words):
    """`hilctl emulate` with motors answering in the other format than the run's bus (their bit-rate
    register already the bus's, not yet in effect): the run's preflight names the joint and the mismatch
    in one line and exits 2, before any enable, without waiting out the replies."""
    with Emulator(profile, *OTHER_FORMAT[profile]) as emulator:
        run = start_run(profile, tmp_path, 1.0)
        out, err = finish(run)
        emulator.stop()
    assert run.returncode == 2 and "Traceback" not in err, f"{out}\n{err}"
    assert words in err and "joint 1" in err, err
    assert not list(tmp_path.glob("*.mcap"))


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_the_emulated_arm_killed_mid_run_is_a_safe_stop(tmp_path, profile):
    """SIGKILL the emulator once 20 cycles' worth of replies have passed (bring-up included): the client
    stops on the silence after max_stale_cycles (3), logs the fault and the stop, and sends every motor
    its disable (MIT: FD; CiA 402: controlword 0x06 and NMT pre-operational), though nothing answers."""
    with Emulator(profile) as emulator:
        run = start_run(profile, tmp_path, 60.0)
        wait_for_log(tmp_path, run)
        wait_for_frames(CYCLE_REPLIES[profile], 20 * 6, run)
        emulator.kill()
    out, err = finish(run)
    assert run.returncode == 1 and "Traceback" not in err, f"{out}\n{err}"

    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    # Killed mid-run: the loop ran (the replies waited for include the bring-up's, most of them in a slow
    # guest: 7 cycles had run under a one-core quota at 1 Hz), and stopped long before its 60 s.
    assert log.complete and 1 <= len(log.k) < 60 * RATE_HZ
    fault, stop = (next(e for e in log.events if e["kind"] == kind) for kind in ("fault", "stop"))
    assert "no feedback from joint" in fault["reason"] and stop["reason"] == fault["reason"]
    logged = frames(path)
    last_reply = max(i for i, f in enumerate(logged) if f["dir"] == "rx")
    # 3 silent cycles make the fault; the frames' and cycles' clocks start apart, hence some slack.
    assert log.t[-1] - logged[last_reply]["t"] <= 8 / RATE_HZ
    data = {(f["id"], bytes.fromhex(f["data"])) for f in logged[last_reply:] if f["dir"] == "tx"}
    if profile == "canbus":
        assert {(i, DISABLE) for i in range(1, 7)} <= data
    else:
        shutdown = {i for i, d in data if 0x201 <= i <= 0x206 and int.from_bytes(d[:2], "little") == CW_SHUTDOWN}
        pre_operational = {d[1] for i, d in data if i == 0 and d[0] == NMT_PRE_OPERATIONAL}
        assert shutdown == set(range(0x201, 0x207)) and pre_operational == set(range(1, 7))


WATCHDOG_LINE = (r"joint (\d): disabled by its own watchdog ([\d.]+) ms after it last heard the host "
                 r"\(timeout ([\d.]+) ms\)")


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_a_sigkilled_host_leaves_every_motor_to_its_own_watchdog(tmp_path, profile):
    """SIGKILL the run (not the arm) once 20 cycles' worth of replies have passed: no stop sequence, no
    disable frame. The emulator's output shows each joint disabled by its own watchdog, the one the run
    set at bring-up (Damiao TIMEOUT; CiA 402 the consumer heartbeat time on the host's heartbeat, which
    SocketCAN's broadcast manager sent from the kernel and dropped with the killed process's socket),
    never before its timeout (WATCHDOG_S)."""
    with Emulator(profile) as emulator:
        run = start_run(profile, tmp_path, 60.0)
        wait_for_log(tmp_path, run)
        wait_for_frames(CYCLE_REPLIES[profile], 20 * 6, run)
        run.send_signal(signal.SIGKILL)
        finish(run)
        trips = emulator.wait_for(WATCHDOG_LINE, 6)
        emulator.stop()
    assert sorted(int(j) for j, _, _ in trips) == [1, 2, 3, 4, 5, 6]
    assert all(float(t) == pytest.approx(WATCHDOG_S * 1e3, abs=1.0) and float(s) >= float(t)
               for _, s, t in trips), trips
    print(f"{profile}: watchdog trips after SIGKILL (ms): {[float(s) for _, s, _ in trips]} (timeout "
          f"{float(trips[0][2]):.1f} ms)")


class ShapedQueue:
    """vcan0 made a slow bus with a short transmit queue, for the given CAN IDs only: they go through a
    100 kbit/s token bucket whose queue holds `txqueuelen` frames (a pfifo takes the device's), so that
    one cycle's burst of commands overflows it and sends fail with ENOBUFS. Other frames (the emulated
    motors' replies: other nodes on a real bus) pass unshaped."""

    def __init__(self, ids: list[int], txqueuelen: int):
        self.ids, self.txqueuelen = ids, txqueuelen
        self.saved = Path(f"/sys/class/net/{VCAN}/tx_queue_len").read_text().strip()

    def _tc(self, *args: str) -> str:
        return subprocess.run(["tc", *args], check=True, capture_output=True, text=True).stdout

    def __enter__(self) -> ShapedQueue:
        subprocess.run(["ip", "link", "set", VCAN, "txqueuelen", str(self.txqueuelen)], check=True)
        self._tc("qdisc", "add", "dev", VCAN, "root", "handle", "1:", "prio", "bands", "2", "priomap", *["1"] * 16)
        self._tc("qdisc", "add", "dev", VCAN, "parent", "1:1", "handle", "10:", "tbf", "rate", "100kbit",
                 "burst", "16", "latency", "1s")
        self._tc("qdisc", "add", "dev", VCAN, "parent", "10:1", "handle", "20:", "pfifo")
        # The other band gets a queue of its own: with the device's (one frame), two senders at once (the
        # host's register requests, the arm's six replies) overflowed it, and a reply was lost.
        self._tc("qdisc", "add", "dev", VCAN, "parent", "1:2", "handle", "30:", "pfifo", "limit", "1000")
        match = "canid(" + " ".join(f"sff 0x{i:x}" for i in self.ids) + ")"
        self._tc("filter", "add", "dev", VCAN, "parent", "1:", "basic", "match", match, "flowid", "1:1")
        assert f"limit {self.txqueuelen}p" in self._tc("qdisc", "show", "dev", VCAN)
        return self

    def dropped(self) -> int:
        """Frames the short queue refused (each one an ENOBUFS for its sender)."""
        stats = self._tc("-s", "qdisc", "show", "dev", VCAN, "parent", "10:1")
        return int(re.search(r"dropped (\d+)", stats)[1])

    def __exit__(self, *exc) -> None:
        subprocess.run(["tc", "qdisc", "del", "dev", VCAN, "root"], check=False)
        subprocess.run(["ip", "link", "set", VCAN, "txqueuelen", self.saved], check=False)


def test_a_cycle_that_overflows_the_transmit_queue_is_retried_not_fatal(tmp_path):
    """Six MIT commands a cycle, sent back to back, into a transmit queue of one at 100 kbit/s (a frame
    leaves every 1.28 ms): a send fails with ENOBUFS whenever a command follows the one before within
    1.28 ms (in the VM the six leave about 0.5 ms apart), the bounded back-off (up to 1.55 ms) waits for
    room, and the run completes with every command sent and each refused frame retried. (A queue of
    three at 200 kbit/s overflowed only when the host sent faster than the VM on a busy machine does.)"""
    needs_net_admin()
    with Emulator("canbus") as emulator, ShapedQueue(ids=[1, 2, 3, 4, 5, 6], txqueuelen=1) as queue:
        run = start_run("canbus", tmp_path, 4.0)
        out, err = finish(run)
        dropped = queue.dropped()
        _, errors = emulator.stop()
    assert run.returncode == 0 and "Traceback" not in err, f"{out}\n{err}"
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    counts = reply_counts(log)
    assert log.complete and next(e for e in log.events if e["kind"] == "stop")["reason"] == "completed"
    assert counts["send retries"] == dropped > 0  # each frame the queue refused, hilctl sent again
    assert counts["missing"] <= 0.05 * counts["expected"], counts
    assert errors == 0


@pytest.mark.parametrize("profile, requests, answer_ids", [
    # MIT: disable (FD) to each motor, answered on its MST_ID.
    ("canbus", [(i, DISABLE) for i in range(1, 7)], set(range(0x11, 0x17))),
    # CiA 402: an SDO upload of the device type (0x1000) from each drive, answered on 0x580 + node.
    ("canbus-cia402", [(0x600 + n, bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0])) for n in range(1, 7)],
     set(range(0x581, 0x587))),
])
def test_the_emulator_process_receives_only_the_frames_it_answers(profile, requests, answer_ids):
    """Before six requests, 100 frames it does not serve: foreign ones and another arm's replies on its
    own arm's reply IDs. It answers the six and reports exactly six frames handled: its kernel filter
    dropped the rest (without filters it would count 106)."""
    reply_ids = ids_of(make_driver(load_profile(profile), 6).reply_filters())
    unserved = [*FOREIGN, *((i, False) for i in sorted(reply_ids))]
    with Emulator(profile) as emulator:
        answered = _ask(requests, answer_ids, unserved)
        handled, errors = emulator.stop()
    assert answered == answer_ids
    assert (handled, errors) == (len(requests), 0)


def _ask(requests, answer_ids: set[int], unserved) -> set[int]:
    """Send 100 unserved frames, then the requests; the IDs of the answers that came back."""
    bus = can.Bus(interface="socketcan", channel=VCAN, ignore_config=True,
                  can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in answer_ids])
    try:
        for k in range(100):
            aid, ext = unserved[k % len(unserved)]
            bus.send(can.Message(arbitration_id=aid, is_extended_id=ext, data=b"\x00" * 8))
        for aid, data in requests:
            bus.send(can.Message(arbitration_id=aid, is_extended_id=False, data=data))
        answered, deadline = set(), time.monotonic() + 30
        while answered != answer_ids and time.monotonic() < deadline:
            msg = bus.recv(timeout=1.0)
            if msg is not None:
                answered.add(msg.arbitration_id)
        return answered
    finally:
        bus.shutdown()


@pytest.mark.parametrize("profile", ["canbus", "canbus-cia402"])
def test_both_sides_install_their_filters_in_the_kernel(profile):
    """The host's bus (reply IDs) and the emulator's (the IDs its device serves) carry their filters in
    the kernel (CAN_RAW_FILTER read back from the socket), standard frames only: nothing else is queued
    for them, however busy the bus."""
    lp = load_profile(profile)
    info = drivers.load(lp.profile.driver.name)
    host = make_driver(lp, 6)
    device = info.device(dict(lp.profile.driver.params), 6)
    for filters in (host.reply_filters(), device.request_filters()):
        bus = open_bus("socketcan", VCAN, lp.profile.bus.bitrate, filters)
        try:
            raw = bus.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 1024)  # up to 128 filters
        finally:
            bus.shutdown()
        installed = set(struct.iter_unpack("=II", raw))
        assert installed == {(i, 0x7FF | socket.CAN_EFF_FLAG) for i in ids_of(filters)}


def test_a_reader_that_falls_behind_loses_none_of_a_burst():
    """3000 frames arrive while nobody reads (vcan has no flow control: what does not fit the socket's
    receive buffer is dropped; with the default 208 kB, 278 of them came through): hilctl's bus keeps all
    of them, in order."""
    need(None if os.geteuid() == 0 or _rmem_max() >= RECEIVE_BUFFER_BYTES else
         "needs root (SO_RCVBUFFORCE) or net.core.rmem_max >= 4 MiB to enlarge the receive buffer")
    receiver = open_bus("socketcan", VCAN, 1_000_000, [{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
    sender = can.Bus(interface="socketcan", channel=VCAN, ignore_config=True)
    try:
        for k in range(3000):
            sender.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=k.to_bytes(2, "little")))
        got = []
        while (msg := receiver.recv(timeout=1.0)) is not None:
            got.append(int.from_bytes(msg.data, "little"))
    finally:
        receiver.shutdown()
        sender.shutdown()
    assert got == list(range(3000))


def _rmem_max() -> int:
    try:
        return int(Path("/proc/sys/net/core/rmem_max").read_text())
    except OSError:
        return 0

