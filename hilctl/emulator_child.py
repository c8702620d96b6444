"""The emulated arm's process (`python -m hilctl.emulator_child TRUTH_FD`), started by
hilctl.emulator_process.EmulatorProcess, which describes what passes between the two: the request on
stdin, the readiness line on stdout, the ground truth in shared memory."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading

from hilctl.canrun import ServedArm
from hilctl.clock import tune_for_realtime
from hilctl.emulator import serve, settle_heap
from hilctl.emulator_process import TruthBoard
from hilctl.errors import HilctlError
from hilctl.profile import LoadedProfile


def _die_with_parent() -> None:
    """Linux: the kernel sends SIGKILL to this process when its parent dies, whatever kills it."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # elsewhere the stdin EOF does it


def main(truth_fd: int) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    if os.getppid() == 1:
        return 0  # the parent died before the signal was armed
    request = json.loads(sys.stdin.readline() or "{}")

    def answer(reply: dict) -> None:
        sys.stdout.write(json.dumps(reply) + "\n")
        sys.stdout.flush()

    try:
        lp = LoadedProfile.model_validate(request["profile"])
        served = ServedArm(lp, request["interface"], request["channel"], host="127.0.0.1", port=0)
    except HilctlError as exc:
        answer({"error": str(exc)})
        return 2
    board = TruthBoard(served.robot.n, truth_fd)
    board.write(*served.arm.truth())
    stop = threading.Event()

    def watch_parent() -> None:
        sys.stdin.buffer.read()  # returns at EOF: the parent closed the pipe, or died
        stop.set()

    threading.Thread(target=watch_parent, daemon=True).start()
    # The arm stands in for motors with controllers of their own: it must not wait behind the host's
    # real-time threads for a core, so it runs one priority above them. It sleeps between frames and
    # physics steps, so it cannot starve anything.
    priority = lp.profile.realtime.priority
    tune_for_realtime(min(99, priority + 1) if priority else 0, None)
    settle_heap()
    served.arm.start()
    answer({"ready": True, "interface": served.interface, "channel": served.channel,
            "host": served.host, "port": served.port})
    try:
        serve(served.server, served.bus, stop, answered=lambda: board.write(*served.arm.truth()))
    finally:
        served.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1])))
