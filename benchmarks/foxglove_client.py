"""A Foxglove WebSocket client in the standard library: what the bench's live-view figures and the
tests use to watch a run served by ``--foxglove`` (:mod:`agents.live_view`)."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
import time
from typing import Any, Callable, NamedTuple, Sequence

SUBPROTOCOL = "foxglove.sdk.v1"


class Message(NamedTuple):
    """A message frame as received: its channel's topic, the log time (ns) the server sent, the
    payload, and when it arrived (``time.monotonic()``)."""

    topic: str
    log_time: int
    payload: bytes
    arrived: float


class FoxgloveClient:
    """A Foxglove WebSocket client: connects with the ``foxglove.sdk.v1`` subprotocol, reads the
    server's ``advertise`` (:attr:`channels`, id → channel), subscribes, and collects the binary
    message frames (0x01, u32 subscription id, u64 log time, payload) on a thread as
    :class:`Message` in :attr:`messages`."""

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        host, port = url.removeprefix("ws://").rstrip("/").rsplit(":", 1)
        self._sock = socket.create_connection((host, int(port)), timeout=timeout_s)
        key = base64.b64encode(os.urandom(16)).decode()
        self._sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self._sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed the connection during the handshake")
            head += chunk
        head, self._buf = head.split(b"\r\n\r\n", 1)
        status = head.split(b"\r\n", 1)[0].decode()
        if " 101 " not in status + " ":
            raise ConnectionError(f"no WebSocket upgrade: {status}")
        self.server_info: dict[str, Any] = {}
        self.channels: dict[int, dict[str, Any]] = {}
        self.messages: list[Message] = []
        self._subs: dict[int, str] = {}
        self._cond = threading.Condition()
        self._closed = False
        while not self.channels:   # serverInfo, then advertise
            op, data = self._frame()
            if op == 1:
                self._on_json(json.loads(data))
        self._sock.settimeout(None)
        self._thread = threading.Thread(target=self._read, name="foxglove-client", daemon=True)
        self._thread.start()

    def subscribe(self, topics: Sequence[str] | None = None) -> None:
        """Subscribe to the channels of ``topics`` (every advertised channel if None)."""
        chosen = [c for c in self.channels.values() if topics is None or c["topic"] in topics]
        with self._cond:
            base = len(self._subs)
            subs = [{"id": base + k + 1, "channelId": c["id"]} for k, c in enumerate(chosen)]
            self._subs.update({s["id"]: c["topic"] for s, c in zip(subs, chosen)})
        self._send(json.dumps({"op": "subscribe", "subscriptions": subs}).encode(), 1)

    def wait_for(self, done: Callable[[list[Message]], bool], timeout_s: float) -> bool:
        """Block until ``done(messages)`` holds (True) or ``timeout_s`` passed or the server closed (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not done(self.messages):
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return False
                self._cond.wait(left)
            return True

    def of(self, topic: str) -> list[Message]:
        """The messages received on ``topic``, in arrival order."""
        with self._cond:
            return [m for m in self.messages if m.topic == topic]

    def close(self) -> None:
        try:
            self._send(b"", 8)
        except OSError:
            pass
        self._sock.close()

    # -- the wire ---------------------------------------------------------------------------------

    def _on_json(self, msg: dict[str, Any]) -> None:
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            self.channels.update({int(c["id"]): c for c in msg["channels"]})

    def _read(self) -> None:
        try:
            while True:
                op, data = self._frame()
                if op == 2 and data[:1] == b"\x01":
                    sub, log_time = struct.unpack_from("<IQ", data, 1)
                    with self._cond:
                        self.messages.append(Message(self._subs.get(sub, "?"), log_time, data[13:], time.monotonic()))
                        self._cond.notify_all()
                elif op == 1:
                    self._on_json(json.loads(data))
                elif op == 8:
                    break
        except (OSError, ConnectionError):
            pass
        finally:
            with self._cond:
                self._closed = True
                self._cond.notify_all()

    def _exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ConnectionError("closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _frame(self) -> tuple[int, bytes]:
        """One whole message: (opcode, payload); pings are answered here."""
        op, data = None, b""
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            mask = self._exact(4) if b1 & 0x80 else None
            payload = self._exact(n)
            if mask:
                payload = bytes(c ^ mask[k % 4] for k, c in enumerate(payload))
            code = b0 & 0x0F
            if code == 9:
                self._send(payload, 10)
                continue
            if code != 0:
                op = code
            data += payload
            if b0 & 0x80:
                return int(op or 0), data

    def _send(self, payload: bytes, op: int) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | op]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
                                     if n < 65536 else bytes([0x80 | 127]) + struct.pack(">Q", n))
        self._sock.sendall(head + mask + bytes(c ^ mask[k % 4] for k, c in enumerate(payload)))
