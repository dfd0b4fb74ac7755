"""The embedded CAN bus: a single-threaded hub that python-can's ``remote`` clients connect to.

``python -m bridge.can.can_hub -p PORT`` listens on 127.0.0.1 (another address only with
``--allow-non-loopback``) and speaks python-can-remote's protocol: a WebSocket with subprotocol
``can.binary+json.v1`` (or ``can.json.v1``). A client joins with a ``bus_request`` event and is
answered with ``bus_response``; only then does it receive frames. Every CAN frame of one client
(binary, or a JSON ``message`` event) is time-stamped (``time.time()``, as python-can's virtual
bus does) and forwarded, in order, to every joined client whose ``can_filters`` accept it -- the
sender too if it joined with ``receive_own_messages``. Periodic tasks (``periodic_start`` /
``periodic_stop``, python-can's ``send_periodic``) are run by the hub on absolute deadlines.
With ``--emulate-timing BITRATE DATA_BITRATE`` (``bus.emulate_timing``) each frame is held on a
virtual wire for its bit time (:mod:`bridge.can.virtual_wire`, :mod:`bridge.can.wire_time`: worst-case
stuffing), one at a time, arbitration by identifier, and stamped when it ends.
Other ``bus_request`` config keys, other events and broken frames are refused with an ``error``
event or by closing that one connection: one bad client never costs the bus or another client's
frames, and memory per client is bounded (:data:`MAX_REQUEST`, :data:`MAX_FRAME_BYTES`,
:data:`MAX_OUTPUT_BYTES`, :data:`MAX_TASKS`).

Why not python-can-remote's own server: it runs two threads per client around a virtual bus,
so each frame crosses thread hand-offs (and the GIL) in the server; measured on this 2-core
machine its hops were most of the controller's round trip (p50 about 0.35-0.5 ms into the server
and 0.55-0.9 ms out of it, against 0.1-0.13 ms each with this hub; the realtime benchmark's
round trip p50 is 1.7x longer with it). One ``selectors`` loop forwards a frame with one read
and one write per peer, and a single thread can be given SCHED_FIFO as a whole.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import enum
import heapq
import ipaddress
import itertools
import json
import math
import selectors
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass, field

import can
from can_remote.websocket import get_accept_key as remote_accept_key

from bridge.can import wire_time
from bridge.can.virtual_wire import VirtualWire, arbitration_key_of

BINARY_SUBPROTOCOL, JSON_SUBPROTOCOL = "can.binary+json.v1", "can.json.v1"
SUBPROTOCOL = BINARY_SUBPROTOCOL
CONTINUATION, TEXT, BINARY, CLOSE, PING, PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
OPCODES = frozenset((TEXT, BINARY, CLOSE, PING, PONG))
#: Binary CAN frame of the subprotocol: type byte 1, then timestamp, ID, DLC, flags, data.
BINARY_MESSAGE = 1
HEADER = struct.Struct(">BdIBB")
STAMP = struct.Struct(">d")
FLAG_EXTENDED, FLAG_REMOTE, FLAG_ERROR, FLAG_FD, FLAG_BRS, FLAG_ESI = 0x1, 0x2, 0x4, 0x8, 0x10, 0x20
KNOWN_FLAGS = 0x3F
FD_LENGTHS = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
#: RFC 6455 close codes the hub sends.
PROTOCOL_ERROR, UNSUPPORTED, INVALID_DATA, POLICY, TOO_BIG = 1002, 1003, 1007, 1008, 1009

#: Largest HTTP upgrade request accepted [bytes].
MAX_REQUEST = 16384
#: Largest WebSocket payload accepted [bytes]: a CAN frame is 79 bytes, a JSON event < 1 kB.
MAX_FRAME_BYTES = 65536
#: Output a client may leave unread before it is cut off [bytes] (about 140 000 frames: seconds
#: of a full 1 Mbit/s bus, on top of the kernel's socket buffers).
MAX_OUTPUT_BYTES = 4 << 20
#: Periodic tasks one client may run at once.
MAX_TASKS = 64
#: Shortest period of a periodic task [s] (no CAN frame is shorter than 44 us at 1 Mbit/s).
MIN_PERIOD_S = 1e-4
#: Time a closed connection gets to take its close frame before it is dropped [s].
CLOSE_TIMEOUT_S = 1.0
#: Pause of accept() after the process ran out of file descriptors [s].
ACCEPT_PAUSE_S = 0.1
#: Longest sleep of the loop [s] (how soon :meth:`Hub.stop` takes effect).
SELECT_TIMEOUT_S = 0.5
#: epoll waits in whole milliseconds: a wire deadline nearer than this is slept for instead.
EPOLL_RESOLUTION_S = 1e-3
#: ``bus_request`` config keys the hub accepts but does not use: the bus's bit timing is the
#: hub's own (python-can's own test client passes ``bitrate``; CAN_BITRATE sets it too).
IGNORED_CONFIG = frozenset(("bitrate", "data_bitrate", "fd"))
SUPPORTED_CONFIG = ("receive_own_messages", "can_filters", *sorted(IGNORED_CONFIG))
EVENTS = ("bus_request", "message", "periodic_start", "periodic_stop")
LOOPBACK = "127.0.0.1"
CHANNEL_INFO = "smc-hil embedded hub"


class ProtocolError(Exception):
    """A client broke the protocol: its connection is closed with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason


def is_loopback(host: str) -> bool:
    """True if ``host`` is a loopback IP address (127.0.0.0/8, ::1)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# -- WebSocket framing ---------------------------------------------------------------------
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


def close_frame(code: int, reason: str) -> bytes:
    """A close frame; the reason is cut to the 123 bytes a control frame has room for."""
    return frame(CLOSE, struct.pack(">H", code) + reason.encode()[:123])


def unmask(data: bytes, mask: bytes) -> bytes:
    """XOR ``data`` with the repeated 4-byte ``mask`` (as one big integer: no Python loop)."""
    n = len(data)
    key = (mask * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "big") ^ int.from_bytes(key, "big")).to_bytes(n, "big")


def _check_head(b0: int, b1: int) -> None:
    """RFC 6455 rules this hub enforces on every client frame (raise ProtocolError)."""
    if b0 & 0x70:
        raise ProtocolError(PROTOCOL_ERROR, "reserved bits set (no extension was negotiated)")
    if not b0 & 0x80 or b0 & 0x0F == CONTINUATION:
        raise ProtocolError(UNSUPPORTED, "fragmented messages are not supported")
    if b0 & 0x0F not in OPCODES:
        raise ProtocolError(PROTOCOL_ERROR, f"unknown opcode {b0 & 0x0F}")
    if not b1 & 0x80:
        raise ProtocolError(PROTOCOL_ERROR, "client frames must be masked")


def parse_frame(buf: bytearray, max_bytes: int = MAX_FRAME_BYTES) -> tuple[int, bytes, int] | None:
    """(opcode, unmasked payload, bytes used) of the first complete frame in ``buf``, or None.

    Raises ProtocolError as soon as the header shows a frame the hub refuses (larger than
    ``max_bytes``, fragmented, unmasked, ...): a client never makes the hub buffer more.
    """
    if len(buf) < 2:
        return None
    _check_head(buf[0], buf[1])
    opcode, n, pos = buf[0] & 0x0F, buf[1] & 0x7F, 2
    if n == 126:
        if len(buf) < 4:
            return None
        n, pos = struct.unpack_from(">H", buf, 2)[0], 4
    elif n == 127:
        if len(buf) < 10:
            return None
        n, pos = struct.unpack_from(">Q", buf, 2)[0], 10
    if n > (125 if opcode >= CLOSE else max_bytes):
        raise ProtocolError(TOO_BIG, f"frame of {n} bytes (at most {max_bytes})")
    end = pos + 4 + n
    if len(buf) < end:
        return None
    return opcode, unmask(bytes(buf[end - n:end]), bytes(buf[pos:pos + 4])), end


# -- CAN frames of the subprotocol ---------------------------------------------------------
def can_frame_error(payload: bytes) -> str | None:
    """Why ``payload`` is not a binary CAN frame every python-can client can decode, or None."""
    if len(payload) < HEADER.size:
        return f"binary frame of {len(payload)} bytes (a CAN frame has at least {HEADER.size})"
    kind, _stamp, arb_id, dlc, flags = HEADER.unpack_from(payload)
    n = len(payload) - HEADER.size
    if kind != BINARY_MESSAGE:
        return f"binary frame of type {kind} (only {BINARY_MESSAGE}, a CAN frame)"
    if flags & ~KNOWN_FLAGS:
        return f"unknown flags 0x{flags:02x}"
    if arb_id >= (1 << 29 if flags & FLAG_EXTENDED else 1 << 11):
        return f"arbitration ID 0x{arb_id:x} out of range"
    if flags & FLAG_FD:
        ok = n in FD_LENGTHS and dlc == n and not flags & FLAG_REMOTE
    else:
        ok = not flags & (FLAG_BRS | FLAG_ESI) and (
            (n == 0 and dlc <= 8) if flags & FLAG_REMOTE else n == dlc <= 8)
    return None if ok else f"inconsistent DLC {dlc}, {n} data bytes, flags 0x{flags:02x}"


def pack_message(msg: can.Message) -> bytes:
    """The binary CAN frame of ``msg`` (timestamp 0: the hub stamps it when it forwards)."""
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_FD if msg.is_fd else 0)
             | (FLAG_BRS if msg.bitrate_switch else 0) | (FLAG_ESI if msg.error_state_indicator else 0))
    return HEADER.pack(BINARY_MESSAGE, 0.0, msg.arbitration_id, msg.dlc, flags) + bytes(msg.data)


def frame_of_json(fields) -> bytes:
    """The binary CAN frame of a JSON ``message`` payload (raise ValueError if it is none)."""
    if not isinstance(fields, dict):
        raise ValueError("a message payload must be an object")
    try:
        payload = pack_message(can.Message(**fields, check=True))
    except (TypeError, ValueError, OverflowError, struct.error) as exc:
        raise ValueError(f"not a CAN message: {exc}") from None
    if (error := can_frame_error(payload)) is not None:
        raise ValueError(error)
    return payload


def json_of_frame(payload: bytes) -> dict:
    """The JSON ``message`` payload of a binary CAN frame (python-can-remote's field names)."""
    _kind, stamp, arb_id, dlc, flags = HEADER.unpack_from(payload)
    fields = {"timestamp": stamp, "arbitration_id": arb_id,
              "is_extended_id": bool(flags & FLAG_EXTENDED),
              "is_remote_frame": bool(flags & FLAG_REMOTE),
              "is_error_frame": bool(flags & FLAG_ERROR), "dlc": dlc,
              "data": list(payload[HEADER.size:])}
    if flags & FLAG_FD:
        fields.update(is_fd=True, bitrate_switch=bool(flags & FLAG_BRS),
                      error_state_indicator=bool(flags & FLAG_ESI))
    return fields


@dataclass(frozen=True)
class WireTiming:
    """Bit rates of the emulated wire (``bus.emulate_timing``): ``bitrate`` [bit/s] nominal,
    ``data_bitrate`` [bit/s] the data phase of FD frames with bit-rate switch."""

    bitrate: float
    data_bitrate: float

    def __post_init__(self) -> None:
        if not (self.bitrate > 0 and self.data_bitrate > 0):
            raise ValueError(f"emulated bit rates {self.bitrate}, {self.data_bitrate}: "
                             "both must be > 0 bit/s")

    def frame_time_s(self, payload: bytes) -> float:
        """Time [s] a checked binary CAN frame holds the wire, worst-case bit stuffing
        (:mod:`bridge.can.wire_time`); an error frame is not modelled (0 s)."""
        _kind, _stamp, _arb_id, _dlc, flags = HEADER.unpack_from(payload)
        if flags & FLAG_ERROR:
            return 0.0
        length = 0 if flags & FLAG_REMOTE else len(payload) - HEADER.size
        return wire_time.frame_time_s(length, self.bitrate, bool(flags & FLAG_FD),
                                      self.data_bitrate if flags & FLAG_BRS else 0.0,
                                      extended=bool(flags & FLAG_EXTENDED))


def arbitration_key(payload: bytes) -> tuple[int, int, int, int, int]:
    """:func:`bridge.can.virtual_wire.arbitration_key_of` of a binary CAN frame."""
    _kind, _stamp, arb_id, _dlc, flags = HEADER.unpack_from(payload)
    return arbitration_key_of(arb_id, bool(flags & FLAG_EXTENDED), bool(flags & FLAG_REMOTE),
                              bool(flags & FLAG_FD))


# -- what a client asked for when it joined --------------------------------------------------
Filter = tuple[int, int, "bool | None"]  # can_id, can_mask, extended (None: either)


def _filters(value) -> tuple[Filter, ...]:
    """python-can's ``can_filters`` list, checked (raise ValueError)."""
    if value is None:
        return ()
    if not isinstance(value, list):
        raise ValueError("can_filters must be a list")
    out = []
    for item in value:
        ok = (isinstance(item, dict) and set(item) <= {"can_id", "can_mask", "extended"}
              and all(type(item.get(k)) is int for k in ("can_id", "can_mask"))
              and type(item.get("extended", False)) is bool)
        if not ok:
            raise ValueError(f"can_filters entry {item!r} is not "
                             "{'can_id': int, 'can_mask': int[, 'extended': bool]}")
        out.append((item["can_id"], item["can_mask"], item.get("extended")))
    return tuple(out)


def join_config(payload) -> tuple[bool, tuple[Filter, ...]]:
    """(receive_own_messages, can_filters) of a ``bus_request`` payload (raise ValueError)."""
    config = payload.get("config") if isinstance(payload, dict) else None
    if not isinstance(config, dict):
        raise ValueError("bus_request payload must be {'config': {...}}")
    unknown = sorted(set(config) - set(SUPPORTED_CONFIG))
    if unknown:
        raise ValueError(f"bus config {', '.join(map(repr, unknown))} not supported by the smc-hil "
                         f"hub (supported: {', '.join(SUPPORTED_CONFIG)})")
    own = config.get("receive_own_messages", False)
    if type(own) is not bool:
        raise ValueError("receive_own_messages must be true or false")
    return own, _filters(config.get("can_filters"))


def accepts(filters: tuple[Filter, ...], arb_id: int, extended: bool) -> bool:
    """python-can's software filter rule (BusABC._matches_filters): no filters pass all."""
    if not filters:
        return True
    return any((ext is None or ext == extended) and not (can_id ^ arb_id) & mask
               for can_id, mask, ext in filters)


class State(enum.Enum):
    HANDSHAKE = "handshake"  # waiting for the HTTP upgrade request
    CONNECTED = "connected"  # WebSocket open, waiting for bus_request
    JOINED = "joined"  # bus_response sent: receives frames
    CLOSING = "closing"  # close frame queued; dropped once sent or after CLOSE_TIMEOUT_S


@dataclass(eq=False)
class PeriodicTask:
    """One ``periodic_start``: ``payload`` sent every ``period_s`` from ``start_s`` (monotonic)
    until ``end_s``; missed deadlines are skipped, never caught up in a burst."""

    owner: Client
    payload: bytes
    period_s: float
    start_s: float
    end_s: float | None
    deadline_s: float = 0.0
    active: bool = True

    def next_deadline(self, now_s: float) -> float:
        """The first deadline start + n period after ``now_s``."""
        return self.start_s + (math.floor((now_s - self.start_s) / self.period_s) + 1) * self.period_s


@dataclass(eq=False)
class Client:
    """One connection: handshake first, then WebSocket frames; buffered non-blocking writes."""

    sock: socket.socket
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    state: State = State.HANDSHAKE
    binary: bool = True  # negotiated can.binary+json.v1 (else can.json.v1)
    receive_own: bool = False
    filters: tuple[Filter, ...] = ()
    tasks: dict[int, PeriodicTask] = field(default_factory=dict)
    writing: bool = False  # registered for EVENT_WRITE (output pending)
    close_by_s: float = math.inf


def _task_fields(payload) -> tuple[dict, float, float | None]:
    """(msg, period [s], duration [s] or None) of a ``periodic_start`` payload (raise ValueError)."""
    if not isinstance(payload, dict) or not isinstance(payload.get("msg"), dict):
        raise ValueError("periodic_start payload must be {'msg': {...}, 'period': s, 'duration': s}")
    period, duration = payload.get("period"), payload.get("duration")
    if type(period) not in (int, float) or not MIN_PERIOD_S <= period < math.inf:
        raise ValueError(f"periodic_start period {period!r}: a number of seconds >= {MIN_PERIOD_S}")
    if duration is not None and (type(duration) not in (int, float) or not 0 < duration < math.inf):
        raise ValueError(f"periodic_start duration {duration!r}: null or seconds > 0")
    return payload["msg"], float(period), duration


# -- the hub ---------------------------------------------------------------------------------
class Hub:
    """The forwarding loop. ``port`` 0 picks a free one (see :attr:`port`)."""

    def __init__(self, host: str = LOOPBACK, port: int = 0, allow_non_loopback: bool = False,
                 max_output_bytes: int = MAX_OUTPUT_BYTES, timing: WireTiming | None = None) -> None:
        if not (allow_non_loopback or is_loopback(host)):
            raise ValueError(f"hub host {host!r} is not a loopback address "
                             "(another address only with --allow-non-loopback)")
        self.listener = socket.create_server((host, port), reuse_port=False)
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.max_output_bytes = max_output_bytes
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.listener, selectors.EVENT_READ, None)
        self.accept_paused_until_s: float | None = None
        self.clients: dict[socket.socket, Client] = {}
        self.joined: list[Client] = []  # receivers of frames, in join order
        self.closing: set[Client] = set()
        self.timers: list[tuple[float, int, PeriodicTask]] = []  # heap by deadline
        self._seq = itertools.count()
        self.timing = timing
        self.wire = VirtualWire() if timing else None  # None: frames pass at once
        self.epoch_s = time.time() - time.monotonic()  # wire times (monotonic) to stamps
        self.running = True

    def _timed(self) -> bool:
        """Anything to do at a time rather than on I/O?"""
        return bool(self.timers or self.closing or self.accept_paused_until_s is not None
                    or (self.wire and self.wire.current))

    # -- loop ------------------------------------------------------------------------------
    def serve_forever(self) -> None:
        while self.running:
            timeout = self._timeout_s() if self._timed() else SELECT_TIMEOUT_S
            if 0.0 < timeout < EPOLL_RESOLUTION_S:  # a frame ends sooner than epoll can wake
                time.sleep(timeout)
                timeout = 0.0
            for key, events in self.sel.select(timeout):
                if key.data is None:
                    self._accept()
                    continue
                client = key.data
                if events & selectors.EVENT_READ and client.sock in self.clients:
                    self._on_readable(client)
                if events & selectors.EVENT_WRITE and client.sock in self.clients:
                    self._flush(client)
            if self._timed():
                self._on_time(time.monotonic())
        for client in list(self.clients.values()):
            self._drop(client)
        self.sel.close()
        self.listener.close()

    def _timeout_s(self) -> float:
        """Sleep until the next periodic deadline, accept resumption or close timeout."""
        wake = [t[0] for t in self.timers[:1]]
        wake += [self.accept_paused_until_s] if self.accept_paused_until_s else []
        wake += [c.close_by_s for c in self.closing]
        wake += [self.wire.due_s()] if self.wire and self.wire.current else []
        return max(0.0, min([SELECT_TIMEOUT_S, *(w - time.monotonic() for w in wake)]))

    def _on_time(self, now_s: float) -> None:
        if self.accept_paused_until_s is not None and now_s >= self.accept_paused_until_s:
            self.accept_paused_until_s = None
            self.sel.register(self.listener, selectors.EVENT_READ, None)
        while self.timers and self.timers[0][0] <= now_s:
            _deadline, _seq, task = heapq.heappop(self.timers)
            self._fire(task, now_s)
        for client in [c for c in self.closing if c.close_by_s <= now_s]:
            self._drop(client)
        if self.wire is not None:
            for sender, payload, end_s in self.wire.pop_due(now_s):
                self._deliver(sender, payload, self.epoch_s + end_s)

    def _accept(self) -> None:
        try:
            sock, _addr = self.listener.accept()
        except (BlockingIOError, InterruptedError, ConnectionError):
            return
        except OSError as exc:  # EMFILE, ENFILE, ENOBUFS...: leave the backlog waiting a while
            print(f"smc-hil hub: accept paused for {ACCEPT_PAUSE_S} s: {exc}", file=sys.stderr)
            self.sel.unregister(self.listener)
            self.accept_paused_until_s = time.monotonic() + ACCEPT_PAUSE_S
            return
        try:
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # frames are tiny
        except OSError:  # reset by the peer already
            sock.close()
            return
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
        if client.state is State.CLOSING:
            return  # after our close frame the rest is discarded
        client.inbuf += data
        try:
            if client.state is State.HANDSHAKE:
                self._handshake(client)
            while client.state in (State.CONNECTED, State.JOINED) \
                    and (parsed := parse_frame(client.inbuf)) is not None:
                opcode, payload, used = parsed
                del client.inbuf[:used]
                self._on_frame(client, opcode, payload)
        except ProtocolError as exc:
            self._close(client, exc.code, exc.reason)

    # -- protocol --------------------------------------------------------------------------
    def _handshake(self, client: Client) -> None:
        head, sep, rest = bytes(client.inbuf).partition(b"\r\n\r\n")
        if not sep:
            if len(client.inbuf) > MAX_REQUEST:
                self._refuse(client, f"upgrade request longer than {MAX_REQUEST} bytes")
            return
        lines = head.split(b"\r\n")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            headers[name.strip().lower()] = value.strip()
        key = headers.get(b"sec-websocket-key", b"")
        offered = [p.strip() for p in headers.get(b"sec-websocket-protocol", JSON_SUBPROTOCOL.encode())
                   .decode("latin-1").split(",")]
        chosen = next((p for p in (BINARY_SUBPROTOCOL, JSON_SUBPROTOCOL) if p in offered), None)
        if not lines[0].startswith(b"GET ") or b"websocket" not in headers.get(b"upgrade", b"").lower():
            self._refuse(client, "not a WebSocket upgrade request (GET with Upgrade: websocket)")
        elif not _valid_key(key):
            self._refuse(client, "Sec-WebSocket-Key is not the base64 of 16 bytes")
        elif chosen is None:
            self._refuse(client, f"offer subprotocol {BINARY_SUBPROTOCOL} or {JSON_SUBPROTOCOL}")
        else:
            self._send(client, (
                "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Accept: {accept_key(key)}\r\n"
                f"Sec-WebSocket-Protocol: {chosen}\r\n\r\n").encode())
            client.inbuf = bytearray(rest)
            client.binary = chosen == BINARY_SUBPROTOCOL
            client.state = State.CONNECTED

    def _refuse(self, client: Client, reason: str) -> None:
        """Answer a bad upgrade request with 400 and the reason as its one-line body."""
        body = reason.encode()
        self._send(client, b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain\r\n"
                   b"Content-Length: %d\r\n\r\n%s" % (len(body), body))
        self._begin_close(client)

    def _on_frame(self, client: Client, opcode: int, payload: bytes) -> None:
        if opcode == BINARY:
            if client.state is not State.JOINED:
                raise ProtocolError(POLICY, "CAN frame before bus_request")
            if (error := can_frame_error(payload)) is not None:
                raise ProtocolError(INVALID_DATA, error)
            self._transmit(client, payload)
        elif opcode == TEXT:
            self._on_text(client, payload)
        elif opcode == PING:
            self._send(client, frame(PONG, payload))
        elif opcode == CLOSE:
            self._send(client, frame(CLOSE, payload[:2]))
            self._begin_close(client)

    def _on_text(self, client: Client, payload: bytes) -> None:
        try:
            event = json.loads(payload)
        except (ValueError, RecursionError) as exc:  # RecursionError: "[[[[..." nested deep
            self._error(client, f"not supported by the smc-hil hub: a text frame that is not "
                                f"JSON ({type(exc).__name__})")
            return
        kind = event.get("type") if isinstance(event, dict) else None
        handler = {"bus_request": self._on_bus_request, "message": self._on_message,
                   "periodic_start": self._on_periodic_start,
                   "periodic_stop": self._on_periodic_stop}.get(kind)
        if handler is None:
            self._error(client, f"event {kind!r} is not supported by the smc-hil hub "
                                f"(supported: {', '.join(EVENTS)})")
        elif kind != "bus_request" and client.state is not State.JOINED:
            raise ProtocolError(POLICY, f"event {kind!r} before bus_request")
        else:
            try:
                handler(client, event.get("payload"))
            except ValueError as exc:
                self._error(client, str(exc))

    def _on_bus_request(self, client: Client, payload) -> None:
        if client.state is State.JOINED:
            raise ValueError("bus_request: already joined")
        try:
            client.receive_own, client.filters = join_config(payload)
        except ValueError as exc:  # refused at connect: the client's RemoteBus() raises it
            self._error(client, str(exc))
            self._close(client, POLICY, "bus_request refused")
            return
        self._event(client, "bus_response", {"channel_info": CHANNEL_INFO})
        if client.sock in self.clients:  # frames only after its bus_response (issue 12)
            client.state = State.JOINED
            self.joined.append(client)

    def _on_message(self, client: Client, payload) -> None:
        self._transmit(client, frame_of_json(payload))

    def _on_periodic_start(self, client: Client, payload) -> None:
        fields, period_s, duration_s = _task_fields(payload)
        data = frame_of_json(fields)
        arb_id = HEADER.unpack_from(data)[2]
        if arb_id in client.tasks and client.tasks[arb_id].active:
            client.tasks[arb_id].payload = data  # as python-can-remote: same ID modifies it
            return
        client.tasks = {i: t for i, t in client.tasks.items() if t.active}  # ended ones
        if len(client.tasks) >= MAX_TASKS:
            raise ValueError(f"periodic_start: at most {MAX_TASKS} tasks per client")
        now = time.monotonic()
        task = PeriodicTask(client, data, period_s, now, now + duration_s if duration_s else None)
        client.tasks[arb_id] = task
        self._fire(task, now)

    def _on_periodic_stop(self, client: Client, payload) -> None:
        task = client.tasks.pop(payload, None) if type(payload) is int else None
        if task is None:
            raise ValueError(f"periodic_stop {payload!r}: no such periodic task")
        task.active = False

    def _fire(self, task: PeriodicTask, now_s: float) -> None:
        if not task.active or task.owner.state is not State.JOINED:
            return
        if task.end_s is not None and now_s > task.end_s:
            task.active = False
            return
        self._transmit(task.owner, task.payload)
        task.deadline_s = task.next_deadline(now_s)
        heapq.heappush(self.timers, (task.deadline_s, next(self._seq), task))

    def _error(self, client: Client, text: str) -> None:
        self._event(client, "error", text)

    def _event(self, client: Client, kind: str, payload) -> None:
        self._send(client, frame(TEXT, json.dumps({"type": kind, "payload": payload}).encode()))

    # -- the bus ---------------------------------------------------------------------------
    def _transmit(self, sender: Client, payload: bytes) -> None:
        """Put one checked CAN frame of ``sender`` on the bus: at once, or on the virtual wire
        (delivered when its wire time is over, see :meth:`_on_time`)."""
        if self.wire is None:
            self._deliver(sender, payload)
            return
        offered = self.wire.offer(sender, arbitration_key(payload),
                                  self.timing.frame_time_s(payload), payload, time.monotonic())
        if not offered:  # as a full CAN transmit queue (ENOBUFS): this frame is not sent
            self._error(sender, f"transmit queue full ({self.wire.max_queued} frames waiting "
                                "for the emulated wire): frame dropped")

    def _deliver(self, sender: Client, payload: bytes, stamp_s: float | None = None) -> None:
        """Stamp a frame (now, or the end of its wire time) and queue it to every joined client
        that takes it."""
        stamp = time.time() if stamp_s is None else stamp_s
        stamped = payload[:1] + STAMP.pack(stamp) + payload[9:]
        _kind, _stamp, arb_id, _dlc, flags = HEADER.unpack_from(stamped)
        binary_out = frame(BINARY, stamped)
        text_out = None
        for client in list(self.joined):  # a copy: _send may drop a client
            if (client is sender and not client.receive_own) or (
                    client.filters and not accepts(client.filters, arb_id, bool(flags & FLAG_EXTENDED))):
                continue
            if client.binary:
                self._send(client, binary_out)
                continue
            if text_out is None:  # JSON clients only: built once per frame
                text_out = frame(TEXT, json.dumps(
                    {"type": "message", "payload": json_of_frame(stamped)}).encode())
            self._send(client, text_out)

    # -- writing ---------------------------------------------------------------------------
    def _send(self, client: Client, data: bytes) -> None:
        if len(client.outbuf) + len(data) > self.max_output_bytes:
            print(f"smc-hil hub: client dropped: {len(client.outbuf)} bytes unread",
                  file=sys.stderr)
            self._drop(client)
            return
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
        if client.state is State.CLOSING and not client.outbuf:
            self._drop(client)
            return
        if client.writing != bool(client.outbuf):  # epoll_ctl only when interest changes
            client.writing = bool(client.outbuf)
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.writing else 0)
            self.sel.modify(client.sock, events, client)

    def _close(self, client: Client, code: int, reason: str) -> None:
        """Close one connection with a WebSocket close frame (code, reason)."""
        if client.sock in self.clients:
            self._send(client, close_frame(code, reason))
            self._begin_close(client)

    def _begin_close(self, client: Client) -> None:
        if client.sock not in self.clients:
            return
        self._leave(client)
        client.close_by_s = time.monotonic() + CLOSE_TIMEOUT_S
        self.closing.add(client)
        self._flush(client)

    def _drop(self, client: Client) -> None:
        if self.clients.pop(client.sock, None) is None:
            return
        self._leave(client)
        self.closing.discard(client)
        self.sel.unregister(client.sock)
        client.sock.close()

    def _leave(self, client: Client) -> None:
        """The client receives and sends no more frames; its periodic tasks end."""
        for task in client.tasks.values():
            task.active = False
        client.tasks.clear()  # the frames it sent still go out (issue 16 item 6: a side that
        if client.state is State.JOINED:  # finishes leaves its last frames on the bus)
            self.joined.remove(client)
        client.state = State.CLOSING

    def stop(self, *_args) -> None:
        """Leave :meth:`serve_forever` at its next wake-up (signal-safe)."""
        self.running = False


def _valid_key(key: bytes) -> bool:
    """A Sec-WebSocket-Key is the base64 of 16 bytes (RFC 6455 4.1), so ASCII."""
    try:
        return key.isascii() and len(base64.b64decode(key, validate=True)) == 16
    except binascii.Error:
        return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.can.can_hub", description=__doc__)
    parser.add_argument("-H", "--host", default=LOOPBACK, help="listen address (loopback unless "
                                                                "--allow-non-loopback)")
    parser.add_argument("-p", "--port", type=int, default=0, help="TCP port (0: any free one)")
    parser.add_argument("--allow-non-loopback", action="store_true",
                        help="allow a listen address other than loopback (bus.allow_non_loopback)")
    parser.add_argument("--emulate-timing", nargs=2, type=float, metavar=("BITRATE", "DATA_BITRATE"),
                        help="hold each frame for its wire time at these bit rates [bit/s] "
                             "(bus.emulate_timing)")
    args = parser.parse_args(argv)
    try:
        timing = WireTiming(*args.emulate_timing) if args.emulate_timing else None
        hub = Hub(args.host, args.port, args.allow_non_loopback, timing=timing)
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
