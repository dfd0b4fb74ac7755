"""CAN transports, constructed explicitly from the ``[bus]`` table of a config (no hidden lookup).

- ``socketcan`` -- a kernel CAN interface (``vcan0`` in tests, ``can0`` on a rig);
- ``embedded`` -- works without root and across processes: with ``bus.embedded_server =
  "unix"`` each process is a node of :mod:`bridge.can.unix_bus` (AF_UNIX datagram sockets in the
  bus directory ``bus.channel``; no server, no port; ``smc-hil hil`` makes the directory and
  runs the wire node and python-can-remote's server where asked, :class:`~bridge.can.unix_wire.
  UnixBusHost`); otherwise python-can ``remote`` clients of a server on 127.0.0.1 started by
  ``smc-hil hil`` as a child process (:class:`EmbeddedServer`): the single-threaded hub
  :mod:`bridge.can.can_hub` (absent or ``"hub"``), or python-can-remote's own server hosting a
  ``virtual`` bus (``"can-remote"``);
- ``virtual`` -- python-can's in-process bus, for unit tests only (a child process sees nothing);
- a python-can real-hardware interface of :data:`HARDWARE` (``pcan``, ``kvaser``, ``ixxat``,
  ``vector``, ``slcan``, ``gs_usb``): the vendor's driver sets the bit rate from the config.

Every transport is a :class:`Transport`, itself a python-can bus (``send``, ``recv(timeout)``,
``shutdown`` or ``close``); python-can errors are re-raised as the small tree below.
"""

from __future__ import annotations

import ipaddress
import os
import socket
import subprocess
import sys
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import can

from bridge.can import bus_config
from bridge.can.bus_config import BusConfig
from bridge.can.can_hub import is_loopback
from bridge.can.raw_frames import RawFrame, raw_path, recv_frames, send_frames, skipped_frames
from bridge.can.unix_wire import UnixBusHost
from smc_hil.errors import ConfigError, SmcHilError, UserError

#: Time the embedded server gets to accept connections [s] (generous: slow VMs).
SERVER_START_TIMEOUT_S = 30.0
#: Time the embedded server gets to exit after SIGTERM before it is killed [s].
SERVER_STOP_TIMEOUT_S = 5.0
#: Loopback only: these machines allow no other traffic.
LOOPBACK = bus_config.LOOPBACK


@dataclass(frozen=True)
class HardwareInterface:
    """How a python-can hardware interface is built from ``[bus]``: the kind of its channel
    (``bus.channel`` is a string in the config), whether CAN FD is passed on (``fd=True`` and
    ``data_bitrate``) and what to install when its driver is absent."""

    channel_kind: type
    fd: bool
    install: str


#: python-can's real-hardware interfaces: every one is a real bus (explicit limits required).
HARDWARE: dict[str, HardwareInterface] = {
    "pcan": HardwareInterface(str, False, "PEAK's PCAN-Basic library (libpcanbasic on Linux, "
                              "PCANBasic.dll on Windows); on Linux the peak_usb SocketCAN driver "
                              "is the alternative (transport = \"socketcan\")"),
    "kvaser": HardwareInterface(int, True, "Kvaser CANlib (linuxcan on Linux, the Kvaser driver "
                                "on Windows); on Linux kvaser_usb SocketCAN is the alternative"),
    "ixxat": HardwareInterface(int, True, "the HMS IXXAT VCI driver (Windows) or ECI (Linux)"),
    "vector": HardwareInterface(int, True, "the Vector XL Driver Library (Windows, vxlapi64.dll)"),
    "slcan": HardwareInterface(str, False, "pyserial (pip install pyserial) for the serial-line "
                               "adapter named by bus.channel, e.g. /dev/ttyACM0"),
    "gs_usb": HardwareInterface(int, False, "pyusb (pip install pyusb) and libusb"),
}
TRANSPORTS = ("socketcan", "embedded", "virtual", *HARDWARE)
#: Servers of the embedded transport: name -> argv after the Python executable.
EMBEDDED_SERVERS = {
    "hub": lambda host, port, channel: ["-m", "bridge.can.can_hub", "-H", host, "-p", str(port)],
    "can-remote": lambda host, port, channel: ["-m", "can_remote", "-i", "virtual", "-c", channel,
                                               "-H", host, "-p", str(port)],
    # foreign python-can-remote clients on the unix bus in directory ``channel`` (its options:
    # the nodes' send timeout, bridge/can/unix_remote.py)
    "can-remote-unix": lambda host, port, channel: ["-m", "bridge.can.unix_remote", "-c", channel,
                                                    "-H", host, "-p", str(port)],
}
#: ``bus.embedded_server`` of the unix bus (bridge/can/unix_bus.py), and its python-can name.
UNIX, UNIX_INTERFACE = "unix", "unix_dgram"

try:  # python-can-remote's client raises its own exception when the server's socket closes
    from can_remote.websocket import WebsocketClosed
except ImportError:  # pragma: no cover -- python-can-remote is a dependency
    WebsocketClosed = ConnectionError
#: What a bus raises when its link fails: python-can's errors and, for the embedded transport's
#: remote client, the socket's (the server died: reset, broken pipe, closed WebSocket).
LINK_ERRORS = (can.CanError, OSError, WebsocketClosed)

#: Transports not yet closed (the tests' leak fixture checks it is empty after each test).
OPEN_TRANSPORTS: weakref.WeakSet[Transport] = weakref.WeakSet()


class TransportError(SmcHilError):
    """Base of transport failures."""


class TransportOpenError(TransportError, UserError):
    """The bus could not be opened (no such interface, server not reachable, ...)."""


class TransportIOError(TransportError):
    """Sending or receiving failed on an open bus."""


class TransportClosedError(TransportError):
    """The transport was used after :meth:`Transport.close`."""


#: A bus that is gone, as code that uses a python-can bus directly (canopen) sees it: the
#: Transport's error, or the remote client's socket reset / broken pipe / closed WebSocket.
BUS_LOST_ERRORS = (TransportIOError, ConnectionError, WebsocketClosed)


def shutdown_quietly(bus: can.BusABC) -> None:
    """Shut a python-can bus down; if its peer is gone (the embedded server died) there is
    nothing to close politely: it is only marked shut down (no retry, no warning at exit)."""
    try:
        bus.shutdown()
    except LINK_ERRORS:
        can.BusABC.shutdown(bus)


class Transport(can.BusABC):
    """One open CAN bus, itself a python-can bus (Notifier, listeners, Logger and canopen's
    Network take it as they take any other) over the python-can bus ``bus`` it owns: its errors
    re-raised as the small tree above. Use as a context manager or call :meth:`close`."""

    def __init__(self, bus: can.BusABC, kind: str, channel: str) -> None:
        self.bus, self.kind, self.channel = bus, kind, channel
        self.channel_info = f"{kind} {channel}"
        self._can_protocol = bus.protocol
        #: The raw-frame path of ``bus`` (bridge/can/raw_frames.py): its own, or can.Message.
        self._raw = raw_path(bus)
        super().__init__(channel)
        OPEN_TRANSPORTS.add(self)

    @property
    def closed(self) -> bool:
        return self._is_shutdown

    @closed.setter
    def closed(self, value: bool) -> None:
        """Mark closed without closing (the bus was shut down by its other owner, canopen)."""
        self._is_shutdown = value
        if value:
            OPEN_TRANSPORTS.discard(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame (``timeout`` [s]); raise TransportIOError on failure."""
        self._check_open()
        try:
            self.bus.send(msg, timeout=timeout)
        except LINK_ERRORS as exc:
            raise TransportIOError(f"{self.kind} {self.channel}: send failed: {_why(exc)}") from exc

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Next frame (python-can's filters applied) or None after ``timeout`` [s]."""
        self._check_open()
        try:
            return super().recv(timeout)
        except LINK_ERRORS as exc:
            raise TransportIOError(f"{self.kind} {self.channel}: receive failed: {_why(exc)}") \
                from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.bus.recv(timeout), False

    # -- the raw-frame path (bridge/can/raw_frames.py RawFrameBus), with the same errors ------
    def send_raw(self, arbitration_id: int, data: bytes | bytearray | memoryview, *,
                 is_fd: bool, is_extended_id: bool, bitrate_switch: bool = False) -> None:
        """Send one data frame as bytes (the bus's raw path); raise TransportIOError."""
        try:
            self._raw.send_raw(arbitration_id, data, is_fd=is_fd, is_extended_id=is_extended_id,
                               bitrate_switch=bitrate_switch)
        except LINK_ERRORS as exc:
            self._check_open()
            raise TransportIOError(f"{self.kind} {self.channel}: send failed: {_why(exc)}") from exc

    def send_raw_frames(self, frames) -> None:
        """Several data frames in order, in one go where the bus can
        (:func:`bridge.can.raw_frames.send_frames`); raise TransportIOError."""
        try:
            send_frames(self._raw, frames)
        except LINK_ERRORS as exc:
            self._check_open()
            raise TransportIOError(f"{self.kind} {self.channel}: send failed: {_why(exc)}") from exc

    def recv_raw(self, timeout: float | None) -> RawFrame | None:
        """Next data frame as bytes (no can_filters), or None after ``timeout`` [s]."""
        try:
            return self._raw.recv_raw(timeout)
        except LINK_ERRORS as exc:
            self._check_open()
            raise TransportIOError(f"{self.kind} {self.channel}: receive failed: {_why(exc)}") \
                from exc

    def recv_raw_batch(self, timeout: float | None) -> list[RawFrame] | None:
        """The frames of the next datagram (:func:`bridge.can.raw_frames.recv_frames`: in one
        go where the bus can, else one), or None after ``timeout`` [s]; raise TransportIOError."""
        try:
            return recv_frames(self._raw, timeout)
        except LINK_ERRORS as exc:
            self._check_open()
            raise TransportIOError(f"{self.kind} {self.channel}: receive failed: {_why(exc)}") \
                from exc

    @property
    def skipped_frames(self) -> int:
        """Error and remote frames the raw path passed over."""
        return skipped_frames(self._raw)

    def fileno(self) -> int:
        return self.bus.fileno()

    def shutdown(self) -> None:
        """Shut the bus down (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()  # python-can's periodic tasks of this bus
        OPEN_TRANSPORTS.discard(self)
        self._close_link()

    def _close_link(self) -> None:
        shutdown_quietly(self.bus)

    def close(self) -> None:
        """The same as :meth:`shutdown` (the name callers of a Transport use)."""
        self.shutdown()

    def _check_open(self) -> None:
        if self._is_shutdown:
            raise TransportClosedError(f"{self.kind} {self.channel}: transport is closed")


def _why(exc: BaseException) -> str:
    """``Type: text`` of a link failure on one line."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}{': ' + text if text else ''}"


def open_transport(bus_: BusConfig) -> Transport:
    """Open the transport a checked ``[bus]`` describes (``BusConfig.from_table``; a test builds
    one in code, ``BusConfig("virtual", "ch")``).

    Used: ``transport``, ``channel`` (socketcan/virtual), ``host`` and ``port``
    (embedded; port > 0), ``fd``, ``bitrate`` and ``data_bitrate`` (socketcan ignores bit
    rates: they are set on the interface with ``ip link``).
    """
    kind = bus_.transport
    try:
        if kind == "virtual":
            channel = bus_.channel
            bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        elif kind == "embedded" and bus_.embedded_server == UNIX:
            channel = unix_channel(bus_.channel)
            bus = can.Bus(interface=UNIX_INTERFACE, channel=channel, fd=bus_.fd,
                          send_timeout=bus_.send_timeout_s)
        elif kind == "embedded":
            channel = embedded_url(bus_.host, bus_.port, bus_.allow_non_loopback)
            bus = _join_embedded(channel)
        elif kind == "socketcan":
            channel = bus_.channel
            bus = can.Bus(interface="socketcan", channel=channel, fd=bus_.fd)
        elif kind in HARDWARE:
            channel = bus_.channel
            bus = _open_hardware(kind, bus_)
        else:
            raise TransportOpenError(f"unknown transport {kind!r} (allowed: {', '.join(TRANSPORTS)})")
    except (can.CanError, OSError, ValueError) as exc:
        raise TransportOpenError(f"cannot open {kind} bus {bus_.channel}: {exc}{_hint(kind, exc)}") \
            from exc
    return Transport(bus, kind, channel)


def _join_embedded(url: str) -> can.BusABC:
    """A python-can ``remote`` client joined to the embedded bus at ``url``. Every failure to
    join (refused connection, a server that is not a CAN hub, a join refused by the hub) is one
    TransportOpenError naming the URL: python-can-remote's client raises assorted exceptions."""
    try:
        return can.Bus(interface="remote", channel=url)
    except Exception as exc:  # noqa: BLE001 -- AssertionError, AttributeError, WebsocketClosed...
        text = " ".join(str(exc).split())
        raise TransportOpenError(f"cannot join embedded bus {url}: {type(exc).__name__}"
                                 f"{': ' + text if text else ''}") from None


def hardware_kwargs(kind: str, bus: BusConfig) -> dict:
    """``can.Bus`` keyword arguments of hardware interface ``kind`` from the run's bus."""
    hw = HARDWARE[kind]
    kwargs = {"interface": kind, "channel": hw.channel_kind(bus.channel), "bitrate": bus.bitrate}
    if bus.fd:
        kwargs.update(fd=True, data_bitrate=bus.data_bitrate)
    return kwargs


def _open_hardware(kind: str, bus_cfg: BusConfig) -> can.BusABC:
    try:
        return can.Bus(**hardware_kwargs(kind, bus_cfg))
    except Exception as exc:  # absent drivers fail as OSError, NameError, ImportError, CanError...
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise TransportOpenError(f"cannot open {kind} bus {bus_cfg.channel}: {text} "
                                 f"(install {HARDWARE[kind].install})") from None


def check_bus(bus: BusConfig, source: str) -> None:
    """Rules of ``[bus]`` beyond the schema: a loopback host unless allowed otherwise, a hardware
    channel of the right kind, FD only where the table passes it on."""
    check_embedded(bus, source)
    kind = bus.transport
    if kind not in HARDWARE:
        return
    hw = HARDWARE[kind]
    try:
        hw.channel_kind(bus.channel)
    except ValueError:
        raise ConfigError(source, "bus.channel", f"value {bus.channel!r} is not a channel "
                          f"index of {kind}", 'an integer in a string, e.g. "0"') from None
    if bus.fd and not hw.fd:
        raise ConfigError(source, "bus.fd", f"value True: CAN FD over {kind} is not supported here",
                          "false, or one of " + ", ".join(n for n, h in HARDWARE.items() if h.fd))


def check_embedded(bus: BusConfig, source: str) -> None:
    """``bus.host`` (where the embedded server listens) is a loopback address unless
    ``bus.allow_non_loopback = true`` (these machines, and a HIL bench, allow no other traffic
    by default); ``bus.emulate_timing`` only with the embedded hub or unix bus;
    ``bus.remote_port`` only with the unix bus."""
    if bus.allow_non_loopback:
        try:
            ipaddress.ip_address(bus.host)
        except ValueError:
            raise ConfigError(source, "bus.host", f"value {bus.host!r} is not an IP address",
                              "an IPv4 or IPv6 address, e.g. 127.0.0.1") from None
    elif not is_loopback(bus.host):
        raise ConfigError(source, "bus.host", f"value {bus.host!r} is not a loopback address",
                          f"{LOOPBACK}, or another address with bus.allow_non_loopback = true")
    server = bus.server_kind
    if bus.emulate_timing and (bus.transport != "embedded" or server == "can-remote"):
        raise ConfigError(source, "bus.emulate_timing", "value True: only the embedded transport's "
                          "hub and unix bus emulate wire time", 'false, or bus.transport = '
                          '"embedded" with bus.embedded_server "unix", "hub" or absent')
    if (bus.transport, server) == ("embedded", UNIX) and bus.channel \
            and not os.path.isabs(bus.channel):
        raise ConfigError(source, "bus.channel", f"value {bus.channel!r} is not an absolute "
                          "path: the unix bus's channel is its directory",
                          '"" (smc-hil hil makes one) or an absolute path, e.g. /tmp/smc-hil-bus')
    if bus.remote_port and (bus.transport, server) != ("embedded", UNIX):
        raise ConfigError(source, "bus.remote_port", f"value {bus.remote_port}: only the unix "
                          "bus serves python-can-remote clients besides its nodes",
                          '0, or bus.transport = "embedded" with bus.embedded_server = "unix"')


def _hint(kind: str, exc: Exception) -> str:
    """What to do about the commonest failure: a kernel without SocketCAN (errno 97)."""
    if kind == "socketcan" and getattr(exc, "errno", None) == 97:
        return (" (this kernel has no SocketCAN: `modprobe vcan` and `ip link add dev vcan0 type "
                "vcan` on a kernel that has it, or use bus.transport = \"embedded\")")
    return ""


def embedded_url(host: str, port: int, allow_non_loopback: bool = False) -> str:
    """WebSocket URL of an embedded (python-can-remote) server."""
    if not (allow_non_loopback or is_loopback(host)):
        raise TransportOpenError(f"embedded bus host {host!r}: only {LOOPBACK} is allowed "
                                 "(or loopback; another address needs bus.allow_non_loopback)")
    if port <= 0:
        raise TransportOpenError("embedded bus port is 0: 'smc-hil hil' picks one; "
                                 "run the server yourself and pass --set bus.port=N")
    return f"ws://{host}:{port}/"


def unix_channel(channel: str) -> str:
    """The unix bus's directory, which ``smc-hil hil`` makes when the config leaves it empty."""
    if not channel:
        raise TransportOpenError("embedded bus channel is empty: 'smc-hil hil' makes the unix "
                                 "bus's directory (DIR/can_server.log names it); join it with "
                                 "--set bus.channel=THAT_DIRECTORY")
    return channel


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port on ``host`` that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


class EmbeddedServer:
    """The embedded transport's server, a child process listening on 127.0.0.1.

    Parameters
    ----------
    port : TCP port (0 = pick a free one)
    log_path : file for the server's own log (default: discarded)
    kind : a key of :data:`EMBEDDED_SERVERS`
    """

    def __init__(self, port: int = 0, log_path: Path | None = None, channel: str = "smc_hil",
                 kind: str = "hub", host: str = LOOPBACK, hub_args: tuple[str, ...] = ()):
        if kind not in EMBEDDED_SERVERS:
            raise UserError(f"embedded server {kind!r} (allowed: {', '.join(EMBEDDED_SERVERS)})")
        self.host, self.port = host, port or free_port(host)
        self.channel, self.log_path, self.kind = channel, log_path, kind
        self.hub_args = hub_args if kind in ("hub", "can-remote-unix") else ()
        self.proc: subprocess.Popen | None = None

    @classmethod
    def for_bus(cls, bus: BusConfig, log_path: Path | None = None):
        """The server the run's bus asks for (host, port, kind, hub options); the
        unix bus's :class:`~bridge.can.unix_wire.UnixBusHost` (no server, the same calls)."""
        if bus.embedded_server == UNIX:
            return UnixBusHost(bus, log_path, remote_server=cls)
        args = ("--allow-non-loopback",) if bus.allow_non_loopback else ()
        if bus.emulate_timing:
            args += ("--emulate-timing", str(bus.bitrate), str(bus.data_bitrate))
        return cls(bus.port, log_path, bus.channel, bus.server_kind, bus.host, args)

    @property
    def url(self) -> str:
        return embedded_url(self.host, self.port, allow_non_loopback=True)  # checked at start

    def start(self) -> EmbeddedServer:
        """Start the server and wait until it accepts connections."""
        log = open(self.log_path, "wb") if self.log_path else subprocess.DEVNULL
        try:
            self.proc = subprocess.Popen(
                [sys.executable, *EMBEDDED_SERVERS[self.kind](self.host, self.port, self.channel),
                 *self.hub_args],
                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        finally:
            if log is not subprocess.DEVNULL:
                log.close()
        self._wait_listening()
        return self

    def _wait_listening(self) -> None:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise TransportOpenError(f"embedded CAN server exited with {self.proc.returncode}")
            try:
                with socket.create_connection((self.host, self.port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        self.stop()
        raise TransportOpenError(f"embedded CAN server on port {self.port} did not start "
                                 f"within {SERVER_START_TIMEOUT_S} s")

    def finish(self) -> None:
        """Nothing to hand over before the run's trace closes (the unix bus's wire has)."""

    def stop(self) -> None:
        """Terminate the server (idempotent)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(SERVER_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> EmbeddedServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


#: python-can/SocketCAN channels that are not real buses.
VIRTUAL_CHANNEL_PREFIXES = ("vcan",)


def is_real_bus(bus: BusConfig) -> bool:
    """True for a bus that may carry physical nodes: SocketCAN other than vcan*, and every
    python-can hardware interface (pcan, kvaser, ...: :data:`HARDWARE`)."""
    if bus.transport in HARDWARE:
        return True
    return bus.transport == "socketcan" and not bus.channel.startswith(VIRTUAL_CHANNEL_PREFIXES)
