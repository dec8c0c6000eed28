"""``python -m benchmarks.bench_live_view [--steps N] [--pairs K] [--mcap-steps M]``: what the live
view and the MCAP export cost (README, "Watching a run").

1. The case study over Zenoh (one process per agent, the recorder here), N steps, without the view
   and with it (a Foxglove WebSocket client subscribed to every channel, reading every frame), K
   pairs one after the other in one run: wall per step after the first step, and the ratio
   with / without (the median over the pairs).
2. The case study in process for M steps, exported as MCAP (zstd chunks) with and without
   ``--ros2``: bytes per 1,000 steps, against the run log's.

The WebSocket client (:class:`FoxgloveClient`, standard library only) is also what the tests use.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import socket
import statistics
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path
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


# ------------------------------------------------------------------------------------ figures

def view_cost(steps: int, pairs: int, workdir: Path, timeout_s: float = 600.0) -> dict[str, Any]:
    """Section 1: per-step wall of the case study over Zenoh without and with the live view."""
    from agents.live_view import LiveView
    from benchmarks.bench import _per_step_s, run_over_zenoh
    from dpmtl_core import scenario

    sc = scenario.load("case_study", steps=steps)
    without, with_view, received = [], [], []
    for _ in range(pairs):
        plain = run_over_zenoh(sc, "case_study", workdir, timeout_s)
        view = LiveView(sc.resolved(), port=0)
        client = FoxgloveClient(view.url)
        client.subscribe()
        view.subscribed.wait(10.0)
        try:
            watched = run_over_zenoh(sc, "case_study", workdir, timeout_s, view=view)
            client.wait_for(lambda ms: sum(m.topic == "/certificate" for m in ms) >= steps, 30.0)
            received.append(len(client.messages))
        finally:
            client.close()
            view.close()
        for r in (plain, watched):
            if not r["finished"]:
                raise RuntimeError(f"the case study over Zenoh did not finish: {r['codes']}")
        without.append(_per_step_s(plain["step_ends"]) * 1e3)
        with_view.append(_per_step_s(watched["step_ends"]) * 1e3)
    ratios = [w / p for w, p in zip(with_view, without)]
    return {"steps": steps, "pairs": pairs, "ms_per_step_without": without, "ms_per_step_with": with_view,
            "ratio_median": statistics.median(ratios), "ratios": ratios, "messages_received": received}


def mcap_size(steps: int, workdir: Path) -> dict[str, Any]:
    """Section 2: MCAP bytes per 1,000 steps of the case study, with and without ``--ros2``."""
    from agents.live_view import write_mcap
    from agents.runlog import LOG_FILE
    from agents.supervise import StdoutToStderr
    import agents

    with StdoutToStderr():
        result = agents.run("case_study", transport="inproc", steps=steps, out=workdir / "mcap-run")
    out: dict[str, Any] = {"steps": steps, "log_bytes_per_1000": (result.run_dir / LOG_FILE).stat().st_size * 1000 / steps}
    for ros2 in (False, True):
        path = workdir / f"run{'-ros2' if ros2 else ''}.mcap"
        start = time.perf_counter()
        write_mcap(result.run_dir, path, ros2=ros2)
        key = "mcap_ros2" if ros2 else "mcap"
        out[f"{key}_s"] = time.perf_counter() - start
        out[f"{key}_bytes_per_1000"] = path.stat().st_size * 1000 / steps
    return out


def section(view_steps: int, pairs: int, mcap_steps: int, workdir: Path) -> dict[str, Any]:
    """Both figures, for the bench's JSON."""
    return {"view": view_cost(view_steps, pairs, workdir), "mcap": mcap_size(mcap_steps, workdir)}


def lines(res: dict[str, Any]) -> list[str]:
    """The bench's printed rows of :func:`section`'s result."""
    v, m = res["view"], res["mcap"]
    return [f"live view (--foxglove, a client subscribed to every channel), the case study over Zenoh, "
            f"{v['steps']} steps x {v['pairs']} pairs: "
            f"{statistics.median(v['ms_per_step_without']):.1f} ms/step without, "
            f"{statistics.median(v['ms_per_step_with']):.1f} ms/step with, ratio {v['ratio_median']:.3f}",
            f"MCAP export of the case study ({m['steps']} steps), bytes per 1,000 steps: "
            f"{m['mcap_bytes_per_1000'] / 1e6:.2f} MB, with --ros2 {m['mcap_ros2_bytes_per_1000'] / 1e6:.2f} MB "
            f"(run log {m['log_bytes_per_1000'] / 1e6:.2f} MB)"]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_live_view", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100, help="steps of each run over Zenoh (default 100)")
    p.add_argument("--pairs", type=int, default=3, help="runs without and with the view (default 3)")
    p.add_argument("--mcap-steps", type=int, default=500, help="steps of the exported run (default 500)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dpmtl-bench-view-") as tmp:
        res = section(args.steps, args.pairs, args.mcap_steps, Path(tmp))
    print("\n".join(lines(res)))
    print(json.dumps(res, indent=2), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
