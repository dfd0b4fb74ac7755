"""Helpers of the embedded hub's tests: an in-process hub, a raw WebSocket client that can say
anything, and a well-behaved pair of python-can ``remote`` clients."""

from __future__ import annotations

import base64
import json
import os
import select
import socket
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import can

from bridge.can.bus_config import BusConfig
from bridge.can.can_hub import BINARY, CLOSE, TEXT, Hub
from bridge.can.transport import open_transport

#: How long a test waits for the hub's answer [s] (generous: 2 shared cores).
WAIT_S = 5.0
GOOD_KEY = base64.b64encode(bytes(range(16)))


@contextmanager
def running_hub(**kwargs) -> Iterator[Hub]:
    """A :class:`Hub` on a free loopback port, served by a thread of this process."""
    hub = Hub(**kwargs)
    thread = threading.Thread(target=_serve, args=(hub,), name="hub", daemon=True)
    thread.start()
    hub.thread = thread
    try:
        yield hub
    finally:
        hub.stop()
        try:  # wake the loop now instead of at its next select timeout
            socket.create_connection(("127.0.0.1", hub.port), timeout=1).close()
        except OSError:
            pass
        thread.join(WAIT_S)


def _serve(hub: Hub) -> None:
    """Serve; if the hub dies, close its sockets as the OS does when a hub process dies (else
    its clients would wait on open sockets forever: RemoteBus.shutdown waits for the close)."""
    try:
        hub.serve_forever()
    except BaseException:
        for sock in [hub.listener, *hub.clients]:
            sock.close()
        raise


def bus_cfg(port: int) -> BusConfig:
    """The bus of the embedded transport on ``port`` (the hub on 127.0.0.1, classic CAN)."""
    return BusConfig("embedded", port=port)


def remote_bus(port: int, **config) -> can.BusABC:
    """A python-can ``remote`` client with ``config`` sent in its bus_request."""
    return can.Bus(interface="remote", channel=f"ws://127.0.0.1:{port}/", **config)


def exchange(a, b, arb_id: int = 0x123, data: bytes = b"\x01\x02") -> can.Message | None:
    """``a`` sends one frame; what ``b`` (a Transport or a python-can bus) receives."""
    (a.send)(can.Message(arbitration_id=arb_id, data=data, is_extended_id=arb_id > 0x7FF))
    return b.recv(WAIT_S)


def masked(opcode: int, payload: bytes, fin: bool = True, length: int | None = None) -> bytes:
    """A client-to-server frame; ``length`` overrides the announced payload length."""
    n = len(payload) if length is None else length
    head = bytes((opcode | (0x80 if fin else 0),))
    if n < 126:
        head += bytes((0x80 | n,))
    elif n < 65536:
        head += bytes((0x80 | 126,)) + struct.pack(">H", n)
    else:
        head += bytes((0x80 | 127,)) + struct.pack(">Q", n)
    mask = os.urandom(4)
    return head + mask + bytes(p ^ mask[i % 4] for i, p in enumerate(payload))


class RawClient:
    """A WebSocket client of the hub written for abuse: every byte it sends is the test's."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
        self.buf = bytearray()
        self.eof = False

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> RawClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def upgrade(self, protocol: bytes = b"can.binary+json.v1", key: bytes = GOOD_KEY) -> bytes:
        """Send an upgrade request; return the response's head (status line and headers)."""
        self.sock.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                          b"Connection: Upgrade\r\nSec-WebSocket-Key: " + key +
                          b"\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: " + protocol
                          + b"\r\n\r\n")
        while b"\r\n\r\n" not in self.buf:
            if not self._fill(WAIT_S):
                break
        head, _, rest = bytes(self.buf).partition(b"\r\n\r\n")
        self.buf = bytearray(rest)
        return head

    def join(self, config: dict | None = None, protocol: bytes = b"can.binary+json.v1") -> dict:
        """Upgrade and send a bus_request; return the hub's answer event."""
        assert self.upgrade(protocol).startswith(b"HTTP/1.1 101")
        self.send_event("bus_request", {"config": config or {}})
        return self.read_event()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def send_event(self, kind: str, payload) -> None:
        self.send(masked(TEXT, json.dumps({"type": kind, "payload": payload}).encode()))

    def read_frame(self, timeout_s: float = WAIT_S) -> tuple[int, bytes] | None:
        """(opcode, payload) of the hub's next frame; None on timeout or end of stream."""
        while (got := self._parse()) is None:
            if not self._fill(timeout_s):
                return None
        return got

    def _parse(self) -> tuple[int, bytes] | None:
        if len(self.buf) < 2:
            return None
        n, pos = self.buf[1] & 0x7F, 2
        if n >= 126:
            pos = 4 if n == 126 else 10
            if len(self.buf) < pos:
                return None
            n = int.from_bytes(self.buf[2:pos], "big")
        if len(self.buf) < pos + n:
            return None
        opcode, payload = self.buf[0] & 0x0F, bytes(self.buf[pos:pos + n])
        del self.buf[:pos + n]
        return opcode, payload

    def read_event(self) -> dict:
        got = self.read_frame()
        assert got is not None and got[0] == TEXT, got
        return json.loads(got[1])

    def close_code(self, timeout_s: float = WAIT_S) -> int | None:
        """The code of the hub's close frame (skipping other frames), 1006 if the hub just
        dropped the connection, None if it is still open after ``timeout_s``."""
        while (got := self.read_frame(timeout_s)) is not None:
            if got[0] == CLOSE:
                return struct.unpack(">H", got[1][:2])[0]
        return 1006 if self.eof else None

    def _fill(self, timeout_s: float) -> bool:
        """Read what arrives within ``timeout_s``; False on timeout or end of stream."""
        if self.eof or not select.select([self.sock], [], [], timeout_s)[0]:
            return False
        try:
            data = self.sock.recv(65536)
        except OSError:
            data = b""
        self.eof = not data
        self.buf += data
        return bool(data)


def binary_can(arb_id: int = 0x123, data: bytes = b"\x01", flags: int = 0, dlc: int | None = None) -> bytes:
    """A binary CAN frame of the subprotocol (timestamp 0)."""
    return struct.pack(">BdIBB", 1, 0.0, arb_id, len(data) if dlc is None else dlc, flags) + data


__all__ = ["BINARY", "TEXT", "CLOSE", "WAIT_S", "RawClient", "bus_cfg", "binary_can", "exchange",
           "masked", "open_transport", "remote_bus", "running_hub"]
