"""The emulated arm in a process of its own (`--emulate`), reached over a real python-can interface.

In the host's interpreter the arm would share one GIL with the loop, its bus reader and the log writer,
and every reply would wait for the loop's thread (measured on a slower machine: ≈ 2 ms, more than the
reply deadline). In a child process it answers at once. The two talk over SocketCAN where a vcan0 is
up, else over socketcand on 127.0.0.1 (hilctl.socketcand; python-can's `socketcand` client on the
host), or for CAN FD over a Unix socket (hilctl.unixcan, in a directory only this user can open): all
stay on this machine. The child's side is hilctl.emulator_child.

    parent → child   stdin: one JSON line (the resolved profile, the bus), then nothing; EOF = the
                     parent is gone, and the child exits (also on Linux's parent-death signal)
    child → parent   stdout: one JSON line once the arm answers ({"ready": …, "port": …}, or {"error": …})
    ground truth     (q, q̇, d) of the arm as its replies of each cycle carry it, in a shared memory block
                     under a sequence lock, for the log
"""

from __future__ import annotations

import json
import mmap
import os
import select
import subprocess
import sys
import tempfile
import time

import numpy as np

from hilctl.errors import HilctlError
from hilctl.plants.can import UNIX_INTERFACE

READY_TIMEOUT_S = 300.0  # the child imports NumPy, Pinocchio, python-can and loads (or compiles) kernels


class TruthBoard:
    """The emulated arm's ground truth (q, q̇, d), written by the child, read by the host, in a shared
    memory block: [sequence, q, q̇, d]. The writer makes the sequence odd while it writes; a reader
    retries until it reads the same even sequence before and after its copy (a sequence lock)."""

    def __init__(self, n: int, fd: int | None = None):
        self.n = n
        size = 8 * (1 + 3 * n)
        if fd is None:
            # Memory, not a file on disk: the kernel's write-back of a dirty page of a file mapping can
            # block the writer for milliseconds, every few seconds.
            if hasattr(os, "memfd_create"):
                fd = os.memfd_create("hilctl-truth")
            else:
                with tempfile.TemporaryFile() as f:
                    fd = os.dup(f.fileno())
            os.ftruncate(fd, size)
        self.fd = fd
        self._mm = mmap.mmap(fd, size)
        self._a = np.frombuffer(self._mm, dtype=np.float64)

    def close(self) -> None:
        del self._a  # the view must go before the mapping it views
        self._mm.close()
        os.close(self.fd)

    def write(self, q: np.ndarray, v: np.ndarray, d: np.ndarray) -> None:
        a, n = self._a, self.n
        a[0] += 1
        a[1:1 + n], a[1 + n:1 + 2 * n], a[1 + 2 * n:] = q, v, d
        a[0] += 1

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The latest sample; NaN if none could be read whole (a writer killed mid-write must not hang
        the loop that asks: a write takes microseconds, these tries some tens of milliseconds)."""
        a, n = self._a, self.n
        for _ in range(100_000):
            seq = a[0]
            if seq % 2 == 0:
                copy = a[1:].copy()
                if a[0] == seq:
                    return copy[:n], copy[n:2 * n], copy[2 * n:]
        nan = np.full(n, np.nan)
        return nan, nan.copy(), nan.copy()


class EmulatorProcess:
    """The emulated arm of a profile as a child process: started at once, waited for when needed (the
    child's start-up, a second or more, overlaps the host's own loading of its kernels)."""

    def __init__(self, lp, interface: str, channel: str, n: int):
        self.truth = TruthBoard(n)
        self._socket_dir = None
        if interface == UNIX_INTERFACE and not channel:
            # The socket in a directory of this process's (mode 0700): no other user reaches the arm, and
            # what a killed child leaves behind goes with the directory.
            self._socket_dir = tempfile.TemporaryDirectory(prefix="hilctl-can-")
            channel = os.path.join(self._socket_dir.name, "bus")
        self.interface, self.channel = interface, channel
        self.host = self.port = None
        self._answering = self._closed = False
        self._stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hilctl.emulator_child", str(self.truth.fd)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, pass_fds=(self.truth.fd,),
            start_new_session=True,  # a Ctrl-C at the terminal is the host's to handle: it disables first
        )
        try:
            request = {"profile": json.loads(lp.model_dump_json()), "interface": interface, "channel": channel}
            self.proc.stdin.write(json.dumps(request).encode() + b"\n")
            self.proc.stdin.flush()
        except BaseException:
            self.close()
            raise

    def wait_ready(self) -> None:
        """Until the arm answers on its bus (at once if it already did); closes the child if it never does."""
        if self._answering:
            return
        try:
            ready = self._ready()
        except BaseException:
            self.close()
            raise
        self.interface, self.channel = ready["interface"], ready["channel"]
        self.host, self.port = ready.get("host"), ready.get("port")
        self._answering = True

    def _ready(self) -> dict:
        deadline = time.monotonic() + READY_TIMEOUT_S
        out = self.proc.stdout
        while time.monotonic() < deadline:
            readable, _, _ = select.select([out], [], [], min(0.5, deadline - time.monotonic()))
            if readable:
                line = out.readline()
                if not line:
                    break  # the child is gone
                reply = json.loads(line)
                if "error" in reply:
                    raise HilctlError(f"emulated arm: {reply['error']}")
                return reply
            if self.proc.poll() is not None:
                break
        if self.proc.poll() is None:
            raise HilctlError(f"emulated arm: not ready after {READY_TIMEOUT_S:.0f} s")
        self._stderr.seek(0)
        tail = self._stderr.read().decode(errors="replace").strip().splitlines()[-1:] or ["no message"]
        raise HilctlError(f"emulated arm: the process exited with status {self.proc.returncode} ({tail[0]})")

    def describe(self) -> str:
        where = f" at {self.host}:{self.port}" if self.port else ""
        return f"{self.interface}:{self.channel}{where} (emulated arm, process {self.proc.pid})"

    def close(self) -> None:
        """EOF on its stdin tells the child to stop; it is killed if it does not within 2 s. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()
        self._stderr.close()
        self.truth.close()
        if self._socket_dir is not None:
            self._socket_dir.cleanup()
