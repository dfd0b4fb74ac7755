"""The wire node of the unix bus (``bus.emulate_timing``), and what ``smc-hil hil`` runs for
that bus (:class:`UnixBusHost`).

``python -m bridge.can.unix_wire DIR --emulate-timing BITRATE DATA_BITRATE`` joins the bus in
DIR as :data:`~bridge.can.unix_bus.WIRE_NODE`; from then on every node sends to it alone. It
puts each frame on the virtual wire of :mod:`bridge.can.virtual_wire` (the hub's: a sender's
frames in order, the frame that can start first takes the idle wire, arbitration by identifier
among waiting frames, back-to-back frames exactly one wire time apart in virtual time) for its
bit time (:mod:`bridge.can.wire_time`, worst-case stuffing), and forwards it to every node when
it ends, stamped with that end (epoch seconds). On SIGTERM it first delivers every frame it
still holds: a side that finished leaves its last frames on the bus.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.can import unix_bus as ub
from bridge.can import wire_time
from bridge.can.bus_config import BusConfig
from bridge.can.virtual_wire import VirtualWire, arbitration_key_of

#: Longest sleep of the wire's loop [s] (it looks at its stop flag this often).
POLL_S = 0.1
#: Time the wire node and python-can-remote's server get to start, and to stop [s].
START_TIMEOUT_S, STOP_TIMEOUT_S = 60.0, 10.0


def frame_time_s(data: bytes, bitrate: float, data_bitrate: float) -> float:
    """Time [s] the datagram's frame holds the wire; an error frame is not modelled (0 s)."""
    can_id, length, flags = ub.frame_fields(data)
    if can_id & ub.CAN_ERR_FLAG:
        return 0.0
    fd = bool(flags & ub.CANFD_FDF)
    return wire_time.frame_time_s(0 if can_id & ub.CAN_RTR_FLAG and not fd else length, bitrate,
                                  fd, data_bitrate if flags & ub.CANFD_BRS else 0.0,
                                  extended=bool(can_id & ub.CAN_EFF_FLAG))


def arbitration_key(data: bytes) -> tuple[int, int, int, int, int]:
    can_id, _length, flags = ub.frame_fields(data)
    extended = bool(can_id & ub.CAN_EFF_FLAG)
    return arbitration_key_of(can_id & (ub.CAN_EFF_MASK if extended else ub.CAN_SFF_MASK),
                              extended, bool(can_id & ub.CAN_RTR_FLAG),
                              bool(flags & ub.CANFD_FDF))


class WireNode:
    """The wire as a node of the bus in ``directory``."""

    def __init__(self, directory: str, bitrate: float, data_bitrate: float,
                 send_timeout: float = 0.0) -> None:
        if not (bitrate > 0 and data_bitrate > 0):
            raise ValueError(f"emulated bit rates {bitrate}, {data_bitrate}: both must be > 0 bit/s")
        self.bitrate, self.data_bitrate = bitrate, data_bitrate
        self.bus = ub.UnixDatagramBus(directory, node_name=ub.WIRE_NODE, send_timeout=send_timeout)
        self.wire = VirtualWire()
        self.epoch_s = time.time() - time.monotonic()  # one offset: spacings stay exact
        self.running = True
        self.refused = 0  # frames a full transmit queue refused

    def serve(self) -> None:
        """Until :meth:`stop`, then until every frame it holds is delivered."""
        while True:
            now = time.monotonic()
            for _origin, data, end_s in self.wire.pop_due(now):
                self._forward(data, end_s)
            due = self.wire.due_s()
            if not self.running and due is None:  # idle: leave once nothing more arrives
                data = self.bus.recv_datagram(0.0)
                if data is None:
                    return
                self._offer(data, time.monotonic())
                self.wire.start()
                continue
            data = self.bus.recv_datagram(POLL_S if due is None else max(0.0, due - now))
            now = time.monotonic()
            while data is not None:  # every frame already waiting was offered by now:
                self._offer(data, now)  # an idle wire goes to the one that wins arbitration
                data = self.bus.recv_datagram(0.0)
            self.wire.start()

    def _offer(self, data: bytes, now_s: float) -> None:
        _stamp, origin, _seq = ub.TRAILER.unpack_from(data, ub.CANFD_FRAME.size)
        if not self.wire.offer(origin, arbitration_key(data),
                               frame_time_s(data, self.bitrate, self.data_bitrate), data, now_s,
                               start=False):
            self.refused += 1  # as a full CAN transmit queue: this frame is not sent

    def _forward(self, data: bytes, end_s: float) -> None:
        _stamp, origin, seq = ub.TRAILER.unpack_from(data, ub.CANFD_FRAME.size)
        self.bus.send_datagram(data[:ub.CANFD_FRAME.size]
                               + ub.TRAILER.pack(self.epoch_s + end_s, origin, seq))

    def stop(self, *_args) -> None:
        """Deliver what it holds, then leave (signal-safe)."""
        self.running = False

    def close(self) -> None:
        self.bus.shutdown()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.can.unix_wire", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("directory", help="the bus directory (bus.channel)")
    parser.add_argument("--emulate-timing", nargs=2, type=float, required=True,
                        metavar=("BITRATE", "DATA_BITRATE"), help="bit rates [bit/s]")
    parser.add_argument("--send-timeout", type=float, default=0.0, metavar="S",
                        help="wait this long for a node whose queue is full [s]")
    args = parser.parse_args(argv)
    try:
        node = WireNode(args.directory, *args.emulate_timing, send_timeout=args.send_timeout)
    except (ValueError, OSError, ub.can.CanError) as exc:
        print(f"smc-hil wire: {exc}", file=sys.stderr)
        return 2
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, node.stop)
    print(f"smc-hil wire on {node.bus.directory} at {args.emulate_timing[0]:.0f}/"
          f"{args.emulate_timing[1]:.0f} bit/s", flush=True)
    try:
        node.serve()
    finally:
        print(f"smc-hil wire: delivered all; refused {node.refused} (transmit queue full), "
              f"dropped at full nodes {node.bus.stats()['tx_dropped']}", flush=True)
        node.close()
    return 0


# -- what `smc-hil hil` runs for the unix bus ------------------------------------------------
class UnixBusHost:
    """The unix bus of one ``hil`` run: its directory (``bus.channel``, or a new 0700 one under
    the temporary directory, removed at the end), the wire node (``bus.emulate_timing``) and
    python-can-remote's own server on this bus for foreign clients (``bus.remote_port`` > 0;
    loopback unless ``bus.allow_non_loopback``). Used as :class:`~bridge.can.transport.
    EmbeddedServer` is: ``start``, ``port``, ``channel``, ``proc`` (the wire: it must not die),
    ``finish`` (the wire delivers what it holds), ``stop``.

    ``remote_server`` builds python-can-remote's server (``EmbeddedServer``'s signature:
    port, log path, channel, kind, host), passed in by ``EmbeddedServer.for_bus``: the
    transports' module sits above this one, so this one never imports it."""

    def __init__(self, bus: BusConfig, log_path: Path | None = None,
                 remote_server: Callable[..., Any] | None = None) -> None:
        if bus.remote_port and remote_server is None:
            raise ValueError("bus.remote_port > 0 needs remote_server (EmbeddedServer.for_bus passes it)")
        self.bus, self.log_path, self.remote_server = bus, log_path, remote_server
        self.channel = bus.channel
        self.port = bus.remote_port
        self.proc: subprocess.Popen | None = None
        self.remote = None  # EmbeddedServer of python-can-remote
        self._made_dir = False

    def start(self) -> UnixBusHost:
        if not self.channel:
            self.channel, self._made_dir = tempfile.mkdtemp(prefix="smc-hil-bus-"), True
        ub.prepare_directory(self.channel)
        self._log(f"unix_dgram bus at {self.channel}\n")
        if self.bus.emulate_timing:
            self._start_wire()
        if self.port:
            self.remote = self.remote_server(self.port, self._sibling_log("can_remote.log"),
                                             self.channel, "can-remote-unix", self.bus.host,
                                             ("--send-timeout", str(self.bus.send_timeout_s)))
            self.remote.start()
            self._log(f"python-can-remote server on {self.remote.url} (interface "
                      f"{ub.INTERFACE}, channel {self.channel})\n")
        return self

    def _start_wire(self) -> None:
        cmd = [sys.executable, "-m", "bridge.can.unix_wire", self.channel, "--emulate-timing",
               str(self.bus.bitrate), str(self.bus.data_bitrate),
               "--send-timeout", str(self.bus.send_timeout_s)]
        with open(self.log_path, "ab") if self.log_path else open("/dev/null", "wb") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL)
        wire = Path(self.channel) / ub.WIRE_NODE
        deadline = time.monotonic() + START_TIMEOUT_S
        while not wire.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise ub.can.CanInitializationError(
                    f"the unix bus's wire node did not start (see {self.log_path})")
            time.sleep(0.02)

    def finish(self) -> None:
        """Stop the wire once it delivered every frame it holds (idempotent)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                # a killed wire cannot unlink its node, and every node would go on sending to it
                (Path(self.channel) / ub.WIRE_NODE).unlink(missing_ok=True)

    def stop(self) -> None:
        self.finish()
        if self.remote is not None:
            self.remote.stop()
        if self._made_dir:
            shutil.rmtree(self.channel, ignore_errors=True)

    def _log(self, text: str) -> None:
        if self.log_path:
            with open(self.log_path, "a") as fh:
                fh.write(text)

    def _sibling_log(self, name: str) -> Path | None:
        return self.log_path.with_name(name) if self.log_path else None

    def __enter__(self) -> UnixBusHost:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


if __name__ == "__main__":
    sys.exit(main())
