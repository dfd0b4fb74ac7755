"""The embedded CAN bus: a single-threaded hub that python-can's ``remote`` clients connect to.

``python -m bridge.can_hub -p PORT`` listens on 127.0.0.1 and speaks the client side's protocol
of python-can-remote (a WebSocket, subprotocol ``can.binary+json.v1``): a ``bus_request`` event
is answered with ``bus_response``; every binary CAN frame of one client is time-stamped
(``time.time()``, as python-can's virtual bus does) and forwarded to every other client, in
order; the sender never receives its own frames.

Why not python-can-remote's own server: it runs two threads per client around a virtual bus,
so each frame crosses thread hand-offs (and the GIL) in the server; measured on this 2-core
machine its hops were most of the controller's round trip (p50 about 0.35-0.5 ms into the server
and 0.55-0.9 ms out of it, against 0.1-0.13 ms each with this hub; the realtime benchmark's
round trip p50 is 1.7x longer with it). One ``selectors`` loop forwards a frame with one read
and one write per peer, and a single thread can be given SCHED_FIFO as a whole.
"""

from __future__ import annotations

import argparse
import json
import selectors
import signal
import socket
import struct
import sys
import time

from can_remote.websocket import get_accept_key as remote_accept_key

SUBPROTOCOL = "can.binary+json.v1"
TEXT, BINARY, CLOSE, PING, PONG = 0x1, 0x2, 0x8, 0x9, 0xA
#: Binary CAN frame of the subprotocol: type byte 1, then timestamp, ID, DLC, flags, data.
BINARY_MESSAGE = 1
STAMP = struct.Struct(">d")
#: Largest HTTP upgrade request accepted [bytes].
MAX_REQUEST = 16384
LOOPBACK = "127.0.0.1"
CHANNEL_INFO = "smc-hil embedded hub"


def accept_key(key: bytes) -> str:
    """Sec-WebSocket-Accept for a client's Sec-WebSocket-Key, as python-can-remote's client
    checks it: its magic string differs from RFC 6455's, so use its own function."""
    return remote_accept_key(key.strip().decode("ascii"))


def frame(opcode: int, payload: bytes) -> bytes:
    """An unmasked (server-to-client) WebSocket frame."""
    n = len(payload)
    if n < 126:
        head = bytes((0x80 | opcode, n))
    elif n < 65536:
        head = bytes((0x80 | opcode, 126)) + struct.pack(">H", n)
    else:
        head = bytes((0x80 | opcode, 127)) + struct.pack(">Q", n)
    return head + payload


def unmask(data: bytes, mask: bytes) -> bytes:
    """XOR ``data`` with the repeated 4-byte ``mask`` (as one big integer: no Python loop)."""
    n = len(data)
    key = (mask * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "big") ^ int.from_bytes(key, "big")).to_bytes(n, "big")


def parse_frame(buf: bytearray) -> tuple[int, bytes, int] | None:
    """(opcode, unmasked payload, bytes used) of the first complete frame in ``buf``, or None."""
    if len(buf) < 2:
        return None
    opcode, masked, n, pos = buf[0] & 0x0F, buf[1] & 0x80, buf[1] & 0x7F, 2
    if n == 126:
        if len(buf) < 4:
            return None
        n, pos = struct.unpack_from(">H", buf, 2)[0], 4
    elif n == 127:
        if len(buf) < 10:
            return None
        n, pos = struct.unpack_from(">Q", buf, 2)[0], 10
    end = pos + (4 if masked else 0) + n
    if len(buf) < end:
        return None
    payload = bytes(buf[end - n:end])
    if masked:
        payload = unmask(payload, bytes(buf[pos:pos + 4]))
    return opcode, payload, end


class Client:
    """One connection: handshake first, then WebSocket frames; buffered non-blocking writes."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.open = False  # handshake done
        self.closing = False
        self.writing = False  # registered for EVENT_WRITE (output pending)


class Hub:
    """The forwarding loop. ``port`` 0 picks a free one (see :attr:`port`)."""

    def __init__(self, host: str = LOOPBACK, port: int = 0) -> None:
        if host != LOOPBACK:
            raise ValueError(f"hub host {host!r}: only {LOOPBACK} is allowed")
        self.listener = socket.create_server((host, port), reuse_port=False)
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.listener, selectors.EVENT_READ, None)
        self.clients: dict[socket.socket, Client] = {}
        self.running = True

    # -- loop ------------------------------------------------------------------------------
    def serve_forever(self) -> None:
        while self.running:
            for key, events in self.sel.select(timeout=0.5):
                if key.data is None:
                    self._accept()
                    continue
                client = key.data
                if events & selectors.EVENT_READ:
                    self._on_readable(client)
                if events & selectors.EVENT_WRITE and client.sock in self.clients:
                    self._flush(client)
        for client in list(self.clients.values()):
            self._drop(client)
        self.sel.close()
        self.listener.close()

    def _accept(self) -> None:
        try:
            sock, _addr = self.listener.accept()
        except BlockingIOError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # frames are tiny
        client = Client(sock)
        self.clients[sock] = client
        self.sel.register(sock, selectors.EVENT_READ, client)

    def _on_readable(self, client: Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(client)
            return
        client.inbuf += data
        if not client.open and not self._handshake(client):
            return
        while client.sock in self.clients and (parsed := parse_frame(client.inbuf)) is not None:
            opcode, payload, used = parsed
            del client.inbuf[:used]
            self._on_frame(client, opcode, payload)

    # -- protocol --------------------------------------------------------------------------
    def _handshake(self, client: Client) -> bool:
        head, sep, rest = bytes(client.inbuf).partition(b"\r\n\r\n")
        if not sep:
            if len(client.inbuf) > MAX_REQUEST:
                self._drop(client)
            return False
        headers = {}
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            headers[name.strip().lower()] = value.strip()
        offered = [p.strip() for p in headers.get(b"sec-websocket-protocol", b"").decode().split(",")]
        if b"sec-websocket-key" not in headers or SUBPROTOCOL not in offered:
            self._send(client, b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            client.closing = True
            self._flush(client)
            return False
        self._send(client, (
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {accept_key(headers[b'sec-websocket-key'])}\r\n"
            f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
        client.inbuf = bytearray(rest)
        client.open = True
        return True

    def _on_frame(self, client: Client, opcode: int, payload: bytes) -> None:
        if opcode == BINARY and payload[:1] == bytes((BINARY_MESSAGE,)):
            self._forward(client, payload)
        elif opcode == TEXT:
            try:
                event = json.loads(payload)
            except ValueError:
                event = None
            self._on_event(client, event)
        elif opcode == PING:
            self._send(client, frame(PONG, payload))
        elif opcode == CLOSE:
            self._send(client, frame(CLOSE, payload[:2]))
            client.closing = True
            self._flush(client)

    def _on_event(self, client: Client, event: dict) -> None:
        kind = event.get("type") if isinstance(event, dict) else None
        if kind == "bus_request":
            self._event(client, "bus_response", {"channel_info": CHANNEL_INFO})
        else:  # json-protocol frames and periodic tasks: this hub's clients never send them
            self._event(client, "error", f"event {kind!r} is not supported by the smc-hil hub")

    def _event(self, client: Client, kind: str, payload) -> None:
        self._send(client, frame(TEXT, json.dumps({"type": kind, "payload": payload}).encode()))

    def _forward(self, sender: Client, payload: bytes) -> None:
        stamped = bytearray(payload)
        STAMP.pack_into(stamped, 1, time.time())
        out = frame(BINARY, bytes(stamped))
        for client in list(self.clients.values()):
            if client is not sender and client.open and not client.closing:
                self._send(client, out)

    # -- writing ---------------------------------------------------------------------------
    def _send(self, client: Client, data: bytes) -> None:
        client.outbuf += data
        self._flush(client)

    def _flush(self, client: Client) -> None:
        try:
            while client.outbuf:
                sent = client.sock.send(client.outbuf)
                del client.outbuf[:sent]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._drop(client)
            return
        if client.closing and not client.outbuf:
            self._drop(client)
            return
        if client.writing != bool(client.outbuf):  # epoll_ctl only when interest changes
            client.writing = bool(client.outbuf)
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.writing else 0)
            self.sel.modify(client.sock, events, client)

    def _drop(self, client: Client) -> None:
        if self.clients.pop(client.sock, None) is None:
            return
        self.sel.unregister(client.sock)
        client.sock.close()

    def stop(self, *_args) -> None:
        """Leave :meth:`serve_forever` at its next wake-up (signal-safe)."""
        self.running = False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.can_hub", description=__doc__)
    parser.add_argument("-H", "--host", default=LOOPBACK, help="listen address (loopback only)")
    parser.add_argument("-p", "--port", type=int, default=0, help="TCP port (0: any free one)")
    args = parser.parse_args(argv)
    try:
        hub = Hub(args.host, args.port)
    except (ValueError, OSError) as exc:
        print(f"smc-hil hub: {exc}", file=sys.stderr)
        return 2
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, hub.stop)
    print(f"smc-hil hub listening on ws://{args.host}:{hub.port}/", flush=True)
    hub.serve_forever()
    return 0


if __name__ == "__main__":
    sys.exit(main())
