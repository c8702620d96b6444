"""hilctl's own python-can interface over a Unix socket: CAN FD between processes of this machine.

python-can's socketcand client carries classic frames only (the daemon's FD lines are neither parsed nor
sent), and the kernel here may have no vcan. This interface carries every frame whole — FD, bit-rate
switch, error state indicator and all — between the emulated arm's process (`UnixCanServerBus`, which
listens) and the host (`UnixCanBus`, python-can interface `hilctl-unix`, registered through python-can's
`can.interface` entry points; the channel is the socket's path). A Unix socket is reachable from this
machine only, and its directory's permissions say by whom.

The socket is SOCK_SEQPACKET: each packet is one or more frames, whole, in order; a cycle's frames go in
one packet. A frame is a 14-byte header `<d I B B` (timestamp, arbitration ID, flags, data length) and
its data bytes.
"""

from __future__ import annotations

import collections
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable

import can

_HEADER = struct.Struct("<dIBB")
_EXTENDED, _FD, _BRS, _ESI, _REMOTE, _ERROR = (1 << i for i in range(6))
_MAX_PACKET = 1 << 16


def encode(msgs: list[can.Message]) -> bytes:
    out = []
    for m in msgs:
        flags = ((_EXTENDED if m.is_extended_id else 0) | (_FD if m.is_fd else 0) | (_BRS if m.bitrate_switch else 0)
                 | (_ESI if m.error_state_indicator else 0) | (_REMOTE if m.is_remote_frame else 0)
                 | (_ERROR if m.is_error_frame else 0))
        data = bytes(m.data)
        out.append(_HEADER.pack(m.timestamp or time.time(), m.arbitration_id, flags, len(data)) + data)
    return b"".join(out)


def decode(packet: bytes, channel: str) -> list[can.Message]:
    """The frames of one packet; a packet that does not parse whole yields none (it is not this protocol)."""
    msgs, at = [], 0
    while at < len(packet):
        if at + _HEADER.size > len(packet):
            return []
        t, ident, flags, length = _HEADER.unpack_from(packet, at)
        at += _HEADER.size
        if at + length > len(packet) or length > 64:
            return []
        msgs.append(can.Message(
            timestamp=t, arbitration_id=ident, is_extended_id=bool(flags & _EXTENDED), is_fd=bool(flags & _FD),
            bitrate_switch=bool(flags & _BRS), error_state_indicator=bool(flags & _ESI),
            is_remote_frame=bool(flags & _REMOTE), is_error_frame=bool(flags & _ERROR),
            data=packet[at:at + length], channel=channel, is_rx=True, check=False))
        at += length
    return msgs


def _socket_at(path: str, listen: bool) -> socket.socket:
    """A SOCK_SEQPACKET socket listening at `path`, or connected to it."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        if listen:
            sock.bind(path)
            sock.listen(8)
        else:
            sock.connect(path)
    except OSError as exc:
        sock.close()
        what = "listen at" if listen else "connect to"
        raise can.CanInitializationError(f"cannot {what} {path}: {exc.strerror or exc}") from None
    return sock


class _PacketReader:
    """Frames received on sockets, one packet at a time, queued in order."""

    def __init__(self, channel: str):
        self.channel = channel
        self.received: collections.deque[can.Message] = collections.deque()

    def read(self, sock: socket.socket) -> list[can.Message] | None:
        """The frames of the next packet on `sock`; None when the peer is gone."""
        try:
            packet = sock.recv(_MAX_PACKET)
        except OSError:
            return None
        return decode(packet, self.channel) if packet else None


def _matcher(filters) -> Callable[[can.Message], bool]:
    """python-can's filter semantics (a frame passes if any filter matches), as one call: BusABC's own
    check walks every filter's dict for every frame, ~4 µs a frame with six filters. A filter on one
    whole ID is a set lookup."""
    if not filters:
        return lambda msg: True
    exact, masked = set(), []
    for f in filters:
        ext = f.get("extended")
        full = 0x1FFFFFFF if ext else 0x7FF
        if ext is not None and f["can_mask"] & full == full and 0 <= f["can_id"] <= full:
            exact.add((f["can_id"] & full, ext))
        else:
            masked.append((f["can_id"], f["can_mask"], ext))

    def matches(msg: can.Message) -> bool:
        if (msg.arbitration_id, msg.is_extended_id) in exact:
            return True
        return any((ext is None or ext == msg.is_extended_id) and (cid ^ msg.arbitration_id) & mask == 0
                   for cid, mask, ext in masked)

    return matches


class UnixCanBus(can.BusABC):
    """python-can interface `hilctl-unix`: the host's end, connected to a `UnixCanServerBus` at `channel`.
    It applies the bus's filters itself (python-can's `_apply_filters`), so that BusABC.recv need not."""

    def __init__(self, channel: str, can_filters=None, **kwargs):
        self.channel = self.channel_info = str(channel)
        self._sock = _socket_at(self.channel, listen=False)
        self._reader = _PacketReader(self.channel)
        self._send_lock = threading.Lock()  # canopen's periodic tasks send from their own threads
        self._matches = _matcher(None)
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _apply_filters(self, filters) -> None:
        self._matches = _matcher(filters)

    def _recv_internal(self, timeout: float | None):
        received = self._reader.received
        if not received:
            readable, _, _ = select.select([self._sock], [], [], timeout)
            if not readable:
                return None, True
            msgs = self._reader.read(self._sock)
            if msgs is None:
                raise can.CanOperationError(f"the far end of {self.channel} is gone")
            received.extend(m for m in msgs if self._matches(m))
            if not received:
                return None, True
        return received.popleft(), True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_batch([msg])

    def send_batch(self, msgs: list[can.Message]) -> None:
        """A cycle's frames in one packet: the far end reads them at once."""
        try:
            with self._send_lock:
                self._sock.send(encode(msgs))
        except OSError as exc:
            raise can.CanOperationError(f"send on {self.channel} failed: {exc.strerror or exc}") from None

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


class UnixCanServerBus(can.BusABC):
    """The emulated arm's end: listens at the path `channel`; every frame a client sends is received here
    (and passed on to the other clients, as on a bus), and every frame sent here goes to every client."""

    def __init__(self, channel: str, can_filters=None, **kwargs):
        self.channel = self.channel_info = str(channel)
        self._listener = _socket_at(self.channel, listen=True)
        self._clients: list[socket.socket] = []
        self._reader = _PacketReader(self.channel)
        self._out: list[can.Message] = []  # sent, waiting for flush_tx()
        self._send_lock = threading.Lock()
        self.dropped = 0  # frames a client did not take in time (its receive buffer full)
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _recv_internal(self, timeout: float | None):
        received = self._reader.received
        deadline = None if timeout is None else time.monotonic() + timeout
        while not received:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            readable, _, _ = select.select([self._listener, *self._clients], [], [], wait)
            for sock in readable:
                if sock is self._listener:
                    self._clients.append(self._listener.accept()[0])
                    continue
                msgs = self._reader.read(sock)
                if msgs is None:
                    self._drop(sock)
                    continue
                received.extend(msgs)
                self._write([c for c in self._clients if c is not sock], encode(msgs))
            if not readable:
                return None, False
        return received.popleft(), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queued for every client until flush_tx(): the replies to a cycle's commands leave together."""
        with self._send_lock:
            self._out.append(msg)

    def flush_tx(self) -> None:
        with self._send_lock:
            msgs, self._out = self._out, []
        if msgs:
            self._write(list(self._clients), encode(msgs))

    def _write(self, clients: list[socket.socket], packet: bytes) -> None:
        for client in clients:
            try:
                client.send(packet, socket.MSG_DONTWAIT)
            except BlockingIOError:  # a client that does not read loses frames, as on a full bus queue
                self.dropped += 1
            except OSError:
                self._drop(client)

    def _drop(self, client: socket.socket) -> None:
        client.close()
        if client in self._clients:
            self._clients.remove(client)

    def fileno(self) -> int:
        return self._listener.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        for client in list(self._clients):
            self._drop(client)
        self._listener.close()
        try:
            os.unlink(self.channel)
        except OSError:
            pass
