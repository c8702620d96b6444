"""A Foxglove WebSocket protocol client for the tests, written from the protocol's specification,
independent of the Foxglove SDK that hilctl serves with: the `websockets` package does the WebSocket
framing, this module the protocol's messages. The protocol's subprotocol name was foxglove.websocket.v1;
the SDK's servers take only its new name, foxglove.sdk.v1, for the same messages. The client offers both.

Server → client: JSON text `serverInfo`, `advertise` (channels: id, topic, encoding, schemaName, schema,
schemaEncoding; a binary schema such as protobuf's FileDescriptorSet in base64), `unadvertise`, `status`;
binary frames whose first byte is the opcode, 1 for message data: uint32 subscription id, uint64
timestamp (ns), then the payload, all little-endian. Client → server: JSON `subscribe` with
subscriptions [{id, channelId}].
"""

from __future__ import annotations

import base64
import json
import socket
import struct
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 1
_MESSAGE_HEAD = struct.Struct("<BIQ")


@dataclass
class Received:
    subscription: int
    timestamp: int
    payload: bytes


@dataclass
class Session:
    ws: ClientConnection
    server_info: dict
    channels: dict[str, dict] = field(default_factory=dict)  # topic -> the advertised channel
    subscriptions: dict[int, str] = field(default_factory=dict)  # subscription id -> topic

    def schema_bytes(self, topic: str) -> bytes:
        channel = self.channels[topic]
        if channel.get("schemaEncoding") in ("protobuf", "flatbuffer", "ros2msg_bin"):  # binary: base64
            return base64.b64decode(channel["schema"])
        return channel["schema"].encode()

    def subscribe(self, *topics: str) -> None:
        subs = []
        for topic in topics:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = topic
            subs.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def read_advertised(self, topics: set[str]) -> None:
        """Reads the server's JSON messages until every one of `topics` has been advertised."""
        while not topics <= set(self.channels):
            message = self.ws.recv()
            if isinstance(message, str):
                self._control(json.loads(message))

    def _control(self, message: dict) -> None:
        if message["op"] == "advertise":
            for channel in message["channels"]:
                self.channels[channel["topic"]] = channel
        elif message["op"] == "unadvertise":
            gone = set(message["channelIds"])
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}

    def messages_until_closed(self) -> dict[str, list[Received]]:
        """Every message data frame, by topic, until the server closes the connection."""
        out: dict[str, list[Received]] = {topic: [] for topic in self.subscriptions.values()}
        while True:
            try:
                message = self.ws.recv()
            except ConnectionClosed:
                return out
            if isinstance(message, str):
                self._control(json.loads(message))
            elif message[0] == MESSAGE_DATA:
                _, sub_id, timestamp = _MESSAGE_HEAD.unpack_from(message)
                out[self.subscriptions[sub_id]].append(Received(sub_id, timestamp, message[_MESSAGE_HEAD.size:]))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _socket(url: str, rcvbuf: int | None) -> socket.socket | None:
    if rcvbuf is None:
        return None
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)  # before connecting: it sets the window
    try:
        sock.connect((host, int(port)))
    except OSError:
        sock.close()
        raise
    return sock


@contextmanager
def open_session(url: str, alive, attempts: int = 6000, pause_s: float = 0.05, rcvbuf: int | None = None):
    """A Session once the server listens: tries again while `alive()` (the serving process runs), at most
    `attempts` times. The first message must be serverInfo. The connection is closed on leaving. rcvbuf:
    the socket's receive buffer (a small one makes a slow viewer's backlog show at the server soon)."""
    connected = False
    for _ in range(attempts):
        if not alive():
            raise AssertionError(f"the server at {url} exited before it accepted a connection")
        try:  # proxy=None: a proxy set in the environment is not for loopback
            with connect(url, sock=_socket(url, rcvbuf), subprotocols=list(SUBPROTOCOLS), open_timeout=30,
                         max_size=None, proxy=None) as ws:
                connected = True
                assert ws.subprotocol in SUBPROTOCOLS
                info = json.loads(ws.recv())
                assert info["op"] == "serverInfo", info
                yield Session(ws, info)
                return
        except (ConnectionRefusedError, TimeoutError):
            if connected:
                raise
            time.sleep(pause_s)
    raise AssertionError(f"nothing listened at {url} after {attempts} attempts")
