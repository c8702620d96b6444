"""A socketcand server (raw mode) as a python-can bus: how an emulated arm in another process is reached
without kernel CAN.

socketcand is the Linux daemon that serves a CAN interface over TCP; python-can's `socketcand`
interface is its client. `SocketcandServerBus` is the daemon's side of that protocol for one bus whose
only device is in this process: every frame a client sends is received here (and passed on to the other
clients, as on a bus), and every frame sent here goes to every client. It listens on a loopback address
only: traffic stays on this machine.

The protocol, as the daemon speaks it and python-can parses it:
    server `< hi >`, client `< open CHANNEL >`, server `< ok >`, client `< rawmode >`, server `< ok >`;
    then client `< send ID DLC b0 b1 … >` (hex; 3 ID digits for an 11-bit ID, 8 for a 29-bit one) and
    server `< frame ID SECONDS.USEC DATA >` with DATA one run of hex digits (python-can keeps only the
    first byte of a spaced form, and needs the separator even when there is no data).
"""

from __future__ import annotations

import collections
import ipaddress
import select
import socket
import threading
import time

import can
from can.interfaces.socketcand.socketcand import SocketCanDaemonBus, convert_can_message_to_ascii_message

DEFAULT_PORT = 29536  # socketcand's usual port
_MAX_LINE = 256  # a frame's line is < 60 characters; anything longer is not this protocol


class SocketcandClientBus(SocketCanDaemonBus):
    """python-can's socketcand client, able to send a cycle's frames in one write: one TCP segment for
    six commands instead of six, which the far end reads at once (python-can has no batch send)."""

    def send_batch(self, msgs: list[can.Message]) -> None:
        self._tcp_send("".join(convert_can_message_to_ascii_message(m) for m in msgs))


class _Client:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.buffer = b""
        self.out: list[bytes] = []  # frames waiting for flush_tx()
        self.state = "hello"  # hello → open → raw
        self.raw_since: float | None = None
        self.heard = False  # has sent a frame in raw mode


class SocketcandServerBus(can.BusABC):
    """The server side of socketcand's raw mode, listening on a loopback address (port 0: any free one)."""

    def __init__(self, channel: str = "can0", host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 can_filters=None, **kwargs):
        if not ipaddress.ip_address(host).is_loopback:
            raise can.CanInitializationError(f"the emulated arm serves socketcand on a loopback address only, "
                                             f"not {host}")
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
        except OSError as exc:
            self._listener.close()
            raise can.CanInitializationError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        self._listener.listen(8)
        self.host, self.port = host, self._listener.getsockname()[1]
        self.channel = self.channel_info = channel
        self._clients: list[_Client] = []
        self._received: collections.deque[can.Message] = collections.deque()
        self._send_lock = threading.Lock()  # canopen's periodic tasks send from their own threads
        self._t0 = time.time()
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # --- python-can's BusABC ---

    def _recv_internal(self, timeout: float | None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._received:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            socks = [self._listener] + [c.sock for c in self._clients]
            readable, _, _ = select.select(socks, [], [], wait)
            for sock in readable:
                if sock is self._listener:
                    self._accept()
                    continue
                client = next((c for c in self._clients if c.sock is sock), None)
                if client is not None:  # not dropped meanwhile (a write to it failed)
                    self._read(client)
            if not readable:
                return None, False
        return self._received.popleft(), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queued for every client until flush_tx(): the replies to a cycle's commands leave together."""
        self._broadcast(msg, None)

    def flush_tx(self) -> None:
        with self._send_lock:
            for client in list(self._clients):
                if client.out:
                    data, client.out = b"".join(client.out), []
                    self._write(client, data)

    def shutdown(self) -> None:
        super().shutdown()
        for client in self._clients:
            client.sock.close()
        self._clients.clear()
        self._listener.close()

    def fileno(self) -> int:
        return self._listener.fileno()

    # --- the protocol ---

    def _accept(self) -> None:
        sock, _ = self._listener.accept()
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a frame is a packet, at once
        client = _Client(sock)
        self._clients.append(client)
        self._write(client, b"< hi >")

    def _drop(self, client: _Client) -> None:
        client.sock.close()
        self._clients.remove(client)

    def _read(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.buffer += data
        while (end := client.buffer.find(b">")) != -1:
            line, client.buffer = client.buffer[: end + 1], client.buffer[end + 1:]
            start = line.find(b"<")
            if start == -1 or not self._command(client, line[start:].decode("ascii", "replace")):
                self._drop(client)
                return
        if len(client.buffer) > _MAX_LINE:
            self._drop(client)

    def _command(self, client: _Client, line: str) -> bool:
        """One `< … >` command; False drops the client (it does not speak this protocol)."""
        words = line[1:-1].split()
        if client.state == "hello":
            if words[:1] != ["open"] or len(words) != 2:
                return False
            client.state = "open"
            self._write(client, b"< ok >")
        elif client.state == "open":
            if words != ["rawmode"]:
                return False
            client.state, client.raw_since = "raw", time.monotonic()
            self._write(client, b"< ok >")
        elif words[:1] == ["send"] and len(words) >= 3:
            try:
                msg = _parse_send(words)
            except ValueError:
                return True  # a malformed frame is lost, as on a bus; the connection stays
            client.heard = True
            self._received.append(msg)
            self._broadcast(msg, client)
        return True

    def _broadcast(self, msg: can.Message, sender: _Client | None) -> None:
        now = time.monotonic()
        # python-can's client reads its handshake replies with one recv() each and compares them whole:
        # a frame must not share a packet with the last `< ok >`. A client is sent frames once it has sent
        # one, or 20 ms after the handshake (a listener that never sends).
        to = [c for c in self._clients if c is not sender and c.state == "raw"
              and (c.heard or now - c.raw_since > 0.02)]
        if not to:
            return
        line = _frame_line(msg, time.time()).encode("ascii")
        with self._send_lock:
            for client in to:
                client.out.append(line)

    def _write(self, client: _Client, data: bytes) -> None:
        try:
            client.sock.sendall(data)
        except OSError:
            if client in self._clients:
                self._drop(client)


def _parse_send(words: list[str]) -> can.Message:
    ident, dlc = words[1], int(words[2], 16)
    data = bytes([int(b, 16) for b in words[3:]])
    if len(ident) not in (3, 8) or not 0 <= dlc <= 8 or len(data) != dlc:
        raise ValueError(f"not a classic CAN frame: {' '.join(words)}")
    return can.Message(arbitration_id=int(ident, 16), is_extended_id=len(ident) == 8, data=data,
                       timestamp=time.time(), is_rx=True)


def _frame_line(msg: can.Message, t: float) -> str:
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"< frame {ident} {t:.6f} {bytes(msg.data).hex().upper()} >"
