"""What the live view (`hilctl run --live`, issue 18) costs the control thread, and the rate viewers receive.

    python bench/live_cost.py [--repeat 5] [--seconds 5]

1. The hand-over, timed on the control thread: every write_cycle call of a stepped sim run, through the
   log alone (RunLog) and through the live view's LiveLog in front of it, one cycle in 10 sent (the default
   100 Hz at 1 kHz) and every cycle sent, a viewer subscribed; median, p99, max. The difference of the
   medians is what streaming adds to a cycle's hand-over.
2. The sender thread's CPU time per loop cycle, over the run only: its Python part holds the interpreter's lock the loop
   needs, so this bounds what it can take from the loop beyond the hand-over (a hand-over timing cannot
   see it); unlike wall times it hardly depends on what else the machine runs.
3. The loop per cycle, stepped (as fast as it goes), runs interleaved: no live view; a server nobody
   watches; a server whose viewer (another process: the test suite's protocol client, not the SDK) reads
   every topic, one cycle in 10 and every cycle. Wall and process CPU time (every thread), medians and
   minimums: on a busy machine the wall times say more about the neighbours than about the live view.
4. The rate viewers receive: a run paced to the wall clock as `hilctl run --live` runs it, with a viewer
   in another process: /hil/cycle messages a second, over the run's time and over the viewer's clock, and
   received against cycles run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the suite's protocol client, for the viewer process

from foxglove_ws import free_port, open_session  # noqa: E402

from hilctl.cycle_codec import message_class  # noqa: E402
from hilctl.experiment import Experiment  # noqa: E402
from hilctl.live import LiveLog, LiveServer  # noqa: E402
from hilctl.log import RunLog  # noqa: E402
from hilctl.log_format import CYCLE_TOPIC, EVENT_TOPIC  # noqa: E402
from hilctl.profile import load_profile  # noqa: E402

US = 1e6


def viewer(url: str) -> None:
    """The viewer process: subscribes to every topic, reads until the server closes, prints what came."""
    with open_session(url, alive=lambda: True) as session:
        session.read_advertised({CYCLE_TOPIC, EVENT_TOPIC})
        session.subscribe(*session.channels)
        arrival: list[float] = []
        received = _read_timed(session, arrival)
        cls = message_class(session.schema_bytes(CYCLE_TOPIC))
    cycles = [cls.FromString(m.payload) for m in received[CYCLE_TOPIC]]
    print(json.dumps({"counts": {t: len(m) for t, m in received.items()}, "k": [c.k for c in cycles],
                      "t": [c.t for c in cycles], "arrival": arrival}))


def _read_timed(session, arrival: list) -> dict:
    """messages_until_closed, noting the viewer's clock at each /hil/cycle message."""
    original = session.ws.recv

    def recv():
        message = original()
        if isinstance(message, bytes) and session.subscriptions.get(
                int.from_bytes(message[1:5], "little")) == CYCLE_TOPIC:
            arrival.append(time.monotonic())
        return message

    session.ws.recv = recv
    return session.messages_until_closed()


def start_viewer(port: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--viewer", f"ws://127.0.0.1:{port}"], stdout=subprocess.PIPE,
                            text=True)


def make(log_dir: str, seconds: float, paced: bool = False) -> Experiment:
    return Experiment(load_profile("sim", [f"log.dir={log_dir}", f"duration_s={seconds}"]), "e-e-nftsmc",
                      paced=paced)


def serve(exp: Experiment, every: int) -> LiveServer:
    return LiveServer("127.0.0.1", free_port(), exp.log_fields, exp.robot.n, exp.extra_topics, every)


def timed_calls(exp: Experiment, cls) -> tuple[np.ndarray, np.ndarray]:
    """Every write_cycle call of one run of exp, timed on the control thread, on the log the loop sees;
    and which of them handed a cycle to the viewers."""
    durations, sampled, original, perf = [], [], cls.write_cycle, time.perf_counter

    def timed(self, k, t, values):
        t0 = perf()
        original(self, k, t, values)
        durations.append(perf() - t0)
        sampled.append(getattr(self, "_sampled", False))

    cls.write_cycle = timed
    try:
        exp.run()
    finally:
        cls.write_cycle = original
    return np.array(durations), np.array(sampled)


def per_cycle(exp: Experiment) -> tuple[float, float]:
    """Wall and process CPU time (every thread: the loop, the log writer, the sender, the SDK's) a cycle."""
    t0, c0 = time.perf_counter(), time.process_time()
    result = exp.run()
    n = result.outcome.cycles
    return (time.perf_counter() - t0) / n, (time.process_time() - c0) / n


def watched(log_dir: str, seconds: float, every: int, paced: bool = False):
    """An experiment served with a viewer process subscribed (the server waits for it)."""
    exp = make(log_dir, seconds, paced)
    server = serve(exp, every)
    proc = start_viewer(server.port)
    server.wait_for_viewer()
    exp.live = server
    return exp, server, proc


def finish(server: LiveServer, proc: subprocess.Popen) -> dict:
    server.close()
    out, _ = proc.communicate(timeout=600)
    return json.loads(out)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=5.0, help="simulated seconds a run")
    parser.add_argument("--parts", default="1234", help="which of the measurements to make, e.g. 124")
    parser.add_argument("--viewer", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.viewer:
        viewer(args.viewer)
        return
    with tempfile.TemporaryDirectory() as tmp:
        make(tmp, 0.1).run()  # kernels loaded, caches warm
        if "1" in args.parts:
            hand_over(tmp, args)
        if "2" in args.parts:
            sender(tmp, args)
        if "3" in args.parts:
            loop(tmp, args)
        if "4" in args.parts:
            rate(tmp, args)


def hand_over(tmp: str, args) -> None:
    print("1. write_cycle on the control thread (one run each, stepped, a viewer subscribed where served)")
    base, _ = timed_calls(make(tmp, args.seconds), RunLog)
    base_p50 = np.median(base)
    print(f"   log alone (RunLog): p50 {base_p50 * US:.2f} µs, p99 {np.percentile(base, 99) * US:.2f}, "
          f"max {base.max() * US:.0f}")
    for every in (10, 1):
        exp, server, proc = watched(tmp, args.seconds, every)
        d, sampled = timed_calls(exp, LiveLog)
        finish(server, proc)
        kept = np.median(d[~sampled]) if (~sampled).any() else np.median(d[sampled])
        sent = np.median(d[sampled])
        cost = kept + (sent - kept) / every - base_p50  # a cycle on average, over the log alone
        print(f"   live view, 1 cycle in {every:2d} sent: p50 of the cycles sent {sent * US:.2f} µs, of the others "
              f"{kept * US:.2f}; p99 {np.percentile(d, 99) * US:.2f}, max {d.max() * US:.0f}; "
              f"per cycle over the log alone: {cost * US:+.2f} µs")



def sender(tmp: str, args) -> None:
    print("2. the sender thread's CPU time a loop cycle (a bound on the interpreter time it takes from the "
          "loop), a viewer subscribed")
    for every in (10, 1):
        exp, server, proc = watched(tmp, args.seconds, every)
        clock = time.pthread_getcpuclockid(server.sender_thread())
        c0 = time.clock_gettime(clock)
        cycles = exp.run().outcome.cycles
        cpu = time.clock_gettime(clock) - c0
        finish(server, proc)
        print(f"   1 cycle in {every:2d} sent: {cpu / cycles * US:.2f} µs a cycle "
              f"({server.sent} messages sent, {cpu / max(server.sent, 1) * US:.1f} µs each, polls included)")



def loop(tmp: str, args) -> None:
    print(f"3. loop per cycle, stepped, {args.repeat} interleaved runs of {args.seconds:g} s each: medians (mins)")
    names = ["no live view", "served, nobody watching", "served, viewer, 1 in 10", "served, viewer, every cycle"]
    times = {name: [] for name in names}
    for _ in range(args.repeat):
        times[names[0]].append(per_cycle(make(tmp, args.seconds)))
        exp = make(tmp, args.seconds)
        exp.live = server = serve(exp, 10)
        times[names[1]].append(per_cycle(exp))
        server.close()
        for name, every in ((names[2], 10), (names[3], 1)):
            exp, server, proc = watched(tmp, args.seconds, every)
            times[name].append(per_cycle(exp))
            got = finish(server, proc)
            assert got["counts"][CYCLE_TOPIC] > 0, got["counts"]
    ref = [statistics.median(x[i] for x in times[names[0]]) for i in (0, 1)]
    for name in names:
        w, c = (statistics.median(x[i] for x in times[name]) for i in (0, 1))
        wmin, cmin = (min(x[i] for x in times[name]) for i in (0, 1))
        print(f"   {name:28s} wall {w * US:6.1f} µs (×{w / ref[0]:.3f}; min {wmin * US:.1f}), "
              f"process CPU {c * US:6.1f} µs (×{c / ref[1]:.3f}; min {cmin * US:.1f})")



def rate(tmp: str, args) -> None:
    print("4. rate received by a viewer, a run paced to the wall clock (as `hilctl run --live`)")
    for every in (10, 1):
        exp, server, proc = watched(tmp, args.seconds, every, paced=True)
        result = exp.run()
        got = finish(server, proc)
        t, arrival = np.array(got["t"]), np.array(got["arrival"])
        n = got["counts"][CYCLE_TOPIC]
        span = max(t[-1] - t[0], 1e-9)
        wall = max(arrival[-1] - arrival[0], 1e-9) if arrival.size > 1 else float("nan")
        lost = sorted(set(range(0, result.outcome.cycles, every)) - set(got["k"]))
        print(f"   1 in {every:2d}: {n} /hil/cycle messages of {result.outcome.cycles} cycles run, "
              f"{(n - 1) / span:.1f} a second of run time, {(n - 1) / wall:.1f} a second on the viewer's clock; "
              f"{len(lost)} of the cycles due not received; the run's pace: "
              f"{result.outcome.cycles * exp.dt / result.wall_s:.3f} × real time, "
              f"{result.outcome.timing['missed']} periods slipped")


if __name__ == "__main__":
    main()
