"""``smc-hil monitor --config FILE``: a passive listener on the bus with a live page on 127.0.0.1.

The monitor joins the bus of ``[bus]`` (socketcan, the embedded bus of a running ``hil`` --
``--set bus.port=PORT``, a hardware interface), sends nothing, decodes every frame and serves
one page (``bridge/analysis/monitor_page.html``: a small inline canvas script, no network) that an
event stream (SSE) updates ``monitor.refresh_hz`` times a second. It is its own process (``smc-hil hil
--monitor`` starts it as a child, :class:`MonitorChild`), so it costs the control loop only
what one more receiver of the bus costs (the embedded hub forwards every frame once more) and
CPU time at ``monitor.nice``.

What is shown per cycle k (x axis: t_k; cycle, counter and echo as :mod:`bridge.core.cycle`
says, as the controller reads them):

- smc-dbc (``bridge.can.codec.Codec``): q1, lambda from the measurement PDU, u1, u2 from the
  command answering it. Cycle lateness (realtime): the PDU's bus time stamp against the ideal
  grid t_k, anchored at the earliest phase seen; response: command stamp - PDU stamp.
  E2E rejects: the monitor's own profile 5 check (windowed, as the realtime controller).
- cia402: cycles counted by SYNC as ``hil`` does (:class:`bridge.protocols.cia402.run_view.Cia402RunView`);
  TPDO 1/2 of both drives and the force sensor scaled by ``[cia402]`` (:mod:`bridge.protocols.cia402.
  scaling`, the mapping the master configures, objects typed by the generic 402 dictionary),
  u1, u2 from the RPDOs' target torques through the allocation (11). CANopen has no E2E: the
  rejects plotted are short PDOs.
- Not on the bus: q1_ref, lambda_ref and the sliding outputs s1, s2. They are computed by a
  shadow copy of the scenario's controller (``bridge.config.scenario.make_controller``) stepped on
  the decoded measurements at t_k with the period as dt, as the controller process steps; its
  commands are discarded. With every cycle seen (lockstep, or a realtime run without losses) its
  s1, s2 equal the controller's; a cycle the monitor lost is a gap in s2's integral.
- Bus load per ``monitor.load_window_s``: wire time of the frames seen (``bridge.can.wire_time``,
  worst-case stuffing) over the elapsed time, at ``bus.bitrate``; frame rates by ID.

A monitor that joins after the start of a smc-dbc run knows k only modulo 256 (the E2E counter;
the plant's RUNNING status frame, cycle_index 0, seen before the first measurement fixes it):
then k, t_k and what needs t_k -- the references and s1, s2 -- are unknown and sent as null,
never computed from a wrong t; the plots' t is the time since the monitor joined, and the page
says so.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable, Mapping
from dataclasses import asdict
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import can

from bridge.can import wire_time
from bridge.can.drain import DrainedBus
from bridge.can.transport import free_port, open_transport
from bridge.config.hil_config import child_args, load_hil_config, load_run_scenario
from bridge.config.protocols import part
from bridge.config.run_config import MonitorSettings, RunConfig
from bridge.protocols.base import CYCLE_COLUMNS
from smc_hil.errors import UserError

PAGE = Path(__file__).with_name("monitor_page.html")
LOOPBACK = "127.0.0.1"
#: ``[monitor]`` keys absent from the config take these values (the schema says so too).
DEFAULTS = asdict(MonitorSettings())
#: One row per bus-load window: t of the latest cycle [s], load [1], E2E rejects so far.
WINDOW_COLUMNS = ("t", "bus_load", "rejects")
#: Rows one poll returns at most (a page opened late gets the newest ones first; they are JSON
#: for the page, so this bounds one answer to about 1 MB).
MAX_ROWS_PER_POLL = 4000
#: Receive timeout of the reader: a pending row is published after this long without frames [s].
RECV_TIMEOUT_S = 0.1
#: The child started by ``hil --monitor`` must serve its page within this time [s].
CHILD_START_TIMEOUT_S = 60.0
#: After SIGTERM the child gets this long before it is killed [s].
CHILD_STOP_TIMEOUT_S = 5.0


def monitor_settings(cfg: RunConfig | Mapping) -> dict:
    """``[monitor]`` of a checked config with the defaults of absent keys (page_html's keys)."""
    settings = cfg.monitor if isinstance(cfg, RunConfig) else MonitorSettings.from_table(cfg.get("monitor"))
    return asdict(settings)


# -- what the page reads -----------------------------------------------------------------------
class Store:
    """Rows of the last ``window_s`` of cycles and bus-load windows, shared by the reader
    thread (writes) and the HTTP threads (reads) under one lock; rows are numbered so that a
    poll asks only for what is new (``since``)."""

    def __init__(self, max_cycles: int, max_windows: int, info: dict) -> None:
        self.lock = threading.Lock()
        self.cycles: deque = deque(maxlen=max_cycles)
        self.windows: deque = deque(maxlen=max_windows)
        self.n_cycles = self.n_windows = 0
        self.info = dict(info)  # protocol, mode, notes: static
        self.status: dict = {}  # frames, rates, rejects by reason, bus state: refreshed

    def add_cycle(self, row: tuple) -> None:
        with self.lock:
            self.cycles.append(row)
            self.n_cycles += 1

    def add_window(self, row: tuple, status: dict) -> None:
        with self.lock:
            self.windows.append(row)
            self.n_windows += 1
            self.status.update(status)

    def set_status(self, **status) -> None:
        with self.lock:
            self.status.update(status)

    def since(self, cycle_seq: int, window_seq: int) -> dict:
        """Rows numbered from ``cycle_seq`` / ``window_seq`` on (as many as are kept)."""
        with self.lock:
            return {"c": self.n_cycles, "w": self.n_windows,
                    "cycles": _tail(self.cycles, self.n_cycles - cycle_seq),
                    "windows": _tail(self.windows, self.n_windows - window_seq),
                    "latest": (dict(zip(CYCLE_COLUMNS, map(_json_number, self.cycles[-1])))
                               if self.cycles else None),
                    "info": self.info, "status": dict(self.status)}


def _tail(rows: deque, n: int) -> list:
    """The last ``n`` rows (at most :data:`MAX_ROWS_PER_POLL`), indexed from the right end
    (cheap on a deque): a poll costs what is new, not the whole window."""
    n = min(max(n, 0), len(rows), MAX_ROWS_PER_POLL)
    return [[_json_number(v) for v in rows[i]] for i in range(-n, 0)]


# -- bus load -----------------------------------------------------------------------------------
class BusLoad:
    """Wire time of the frames seen per window, and frame rates by ID.

    ``window_s`` [s], ``bitrate`` / ``data_bitrate`` [bit/s], ``fd``: as ``[bus]``.
    """

    def __init__(self, window_s: float, bitrate: float, fd: bool, data_bitrate: float) -> None:
        self.window_s, self.bitrate, self.fd, self.data_bitrate = window_s, bitrate, fd, data_bitrate
        self.start: float | None = None
        self.busy_s = 0.0
        self.ids: Counter[int] = Counter()
        self.frames = 0
        self._wire: dict[tuple, float] = {}  # wire time [s] by (length, FD, bit-rate switch)

    def on_frame(self, stamp: float, msg: can.Message) -> dict | None:
        """Count one frame at bus time ``stamp`` [s]; at the end of a window (the first frame
        after it) its figures: ``load`` (busy time / elapsed time) and ``rates`` [frames/s]."""
        out = None
        if self.start is None:
            self.start = stamp
        elif stamp - self.start >= self.window_s:
            out = self._close(stamp)
        shape = (len(msg.data), msg.is_fd, msg.bitrate_switch)
        busy = self._wire.get(shape)
        if busy is None:
            busy = self._wire[shape] = wire_time.frame_time_s(
                shape[0], self.bitrate, self.fd and msg.is_fd,
                self.data_bitrate if msg.bitrate_switch else 0.0)
        self.busy_s += busy
        self.ids[msg.arbitration_id] += 1
        self.frames += 1
        return out

    def _close(self, stamp: float) -> dict:
        elapsed = stamp - self.start
        out = {"load": self.busy_s / elapsed,
               "rates": {f"0x{i:03X}": round(n / elapsed, 1) for i, n in sorted(self.ids.items())}}
        self.start, self.busy_s = stamp, 0.0
        self.ids.clear()
        return out


# -- the monitor ----------------------------------------------------------------------------------
class Monitor:
    """Frames in (from the bus or any iterable), rows into a :class:`Store`."""

    def __init__(self, cfg: RunConfig | dict, scenario) -> None:
        run = RunConfig.of(cfg)
        settings = run.monitor
        self.decoder = part(run.protocol, "decoder")(run, scenario)
        bus = run.bus
        self.load = BusLoad(settings.load_window_s, bus.bitrate, bus.fd, bus.data_bitrate)
        keep = max(1, math.ceil(settings.window_s * run.timing.rate_hz))
        windows = max(1, math.ceil(settings.window_s / settings.load_window_s) + 1)
        self.store = Store(keep, windows, self._info(run, scenario, settings))
        self.last_t = 0.0

    @staticmethod
    def _info(run: RunConfig, scenario, settings: MonitorSettings) -> dict:
        decoder = part(run.protocol, "decoder")
        return {"protocol": decoder.label(run), "mode": run.timing.mode,
                "transport": run.transport, "rate_hz": run.timing.rate_hz,
                "scenario": scenario.name, "refresh_hz": settings.refresh_hz,
                "window_s": settings.window_s, "load_window_s": settings.load_window_s,
                "bitrate": run.bus.bitrate, "cycle_columns": CYCLE_COLUMNS,
                "window_columns": WINDOW_COLUMNS,
                "notes": ["q1_ref, lambda_ref, s1, s2 are not on the bus: a shadow copy of the "
                          "scenario's controller computes them from the decoded measurements",
                          "lateness: bus time stamp of each cycle against the ideal grid "
                          "(realtime only; lockstep has no deadlines)",
                          "bus load: wire time of the frames seen at bus.bitrate over the time "
                          "they took (lockstep runs at its own pace, so above 100 % when it is "
                          "faster than the bus could carry)"]}

    def feed(self, msg: can.Message, stamp: float | None = None) -> None:
        """Decode one frame received at bus time ``stamp`` [s] (default: its time stamp)."""
        stamp = msg.timestamp if stamp is None else stamp
        self._publish(self.decoder.on_frame(msg, stamp))
        window = self.load.on_frame(stamp, msg)
        if window is not None:
            rejected = self.decoder.rejected()
            self.store.add_window((self.last_t, window["load"], sum(rejected.values())),
                                  {"rates": window["rates"], "rejected": rejected,
                                   "frames": self.load.frames,
                                   "k_exact": self.decoder.k_exact})

    def idle(self) -> None:
        """No frame for a while: publish the pending row."""
        self._publish(self.decoder.flush())

    def _publish(self, row: list | None) -> None:
        if row is not None:
            self.last_t = row[1]
            self.store.add_cycle(tuple(row))

    def feed_all(self, frames: Iterable[can.Message]) -> None:
        for msg in frames:
            self.feed(msg)
        self.idle()

    def read(self, transport, stop: threading.Event) -> None:
        """Decoding thread: frames from ``transport`` (a :class:`~bridge.can.drain.DrainedBus`
        in ``smc-hil monitor``) until ``stop`` or the bus closes. Frames the bus or the buffer
        lost are counted on the page (``lost``) and told to the decoder before the next frame
        (a long gap may hide a turn of the cycle counter)."""
        self.store.set_status(bus="listening", lost=0)
        lost_of = getattr(transport, "lost", lambda: 0)
        lost = 0
        try:
            while not stop.is_set():
                msg = transport.recv(RECV_TIMEOUT_S)
                now_lost = lost_of()
                if now_lost != lost:
                    getattr(self.decoder, "lost_frames", lambda n: None)(now_lost - lost)
                    lost = now_lost
                    self.store.set_status(lost=lost)
                if msg is None:
                    self.idle()
                else:
                    self.feed(msg, msg.timestamp or time.time())  # the transport's clock
        except Exception as exc:  # noqa: BLE001 -- any end of the bus (hub gone, interface down)
            self.store.set_status(bus=f"closed: {type(exc).__name__}: {exc}")
        self.idle()


def _json_number(v):
    """JSON has no NaN: a value not known is null."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


# -- HTTP ---------------------------------------------------------------------------------------
def page_html(settings: Mapping) -> bytes:
    """The page with its settings inlined (no request but the event stream)."""
    config = json.dumps({k: settings[k] for k in ("refresh_hz", "window_s")})
    return PAGE.read_text().replace("/*MONITOR_CONFIG*/{}", config).encode()


def make_server(store: Store, page: bytes, port: int, refresh_hz: float,
                stop: threading.Event) -> ThreadingHTTPServer:
    """An HTTP server on 127.0.0.1:``port`` (0 = pick) serving ``/`` (the page),
    ``/events?c=N&w=M`` (server-sent events: :meth:`Store.since` as JSON ``refresh_hz`` times a
    second until ``stop``; one wake-up per update, where a poll would cost a connection, a
    thread and a request parse each time) and ``/data?c=N&w=M`` (one snapshot, for tools)."""

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 -- http.server's name
            url = urlparse(self.path)
            q = parse_qs(url.query)
            if url.path == "/":
                self._send(200, "text/html; charset=utf-8", page)
            elif url.path == "/events":
                self._stream(*_resume(self.headers.get("Last-Event-ID"), q))
            elif url.path == "/data":
                body = json.dumps(store.since(_int(q, "c"), _int(q, "w")), allow_nan=False)
                self._send(200, "application/json", body.encode())
            elif url.path == "/favicon.ico":
                self._send(204, "image/x-icon", b"")
            else:
                self._send(404, "text/plain", b"not found")

        def _send(self, code: int, kind: str, body: bytes) -> None:
            self.send_response(code)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _stream(self, c: int, w: int) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            period, due = 1.0 / refresh_hz, time.monotonic()
            try:
                while True:
                    d = store.since(c, w)
                    c, w = d["c"], d["w"]
                    self.wfile.write(f"id: {c},{w}\ndata: {json.dumps(d, allow_nan=False)}"
                                     "\n\n".encode())
                    self.wfile.flush()
                    # absolute deadlines: a slow send delays one update, not the rate
                    due = max(due + period, time.monotonic())
                    if stop.wait(due - time.monotonic()):
                        return
            except (BrokenPipeError, ConnectionResetError):
                return  # the page went away

        def log_message(self, *args) -> None:  # no line per request on stderr
            pass

    try:
        server = ThreadingHTTPServer((LOOPBACK, port), Handler)
    except OSError as exc:
        raise UserError(f"monitor: cannot listen on {LOOPBACK}:{port}: {exc.strerror}") from None
    server.daemon_threads = True
    return server


def _int(query: dict, key: str) -> int:
    try:
        return int(query.get(key, ["0"])[0])
    except ValueError:
        return 0


def _resume(last_event_id: str | None, query: dict) -> tuple[int, int]:
    """Where a stream starts: after the rows of the ``Last-Event-ID`` a reconnecting page
    sends ("c,w"), else from the query."""
    try:
        c, w = (int(x) for x in (last_event_id or "").split(","))
        return c, w
    except ValueError:
        return _int(query, "c"), _int(query, "w")


# -- started by hil --------------------------------------------------------------------------------
class MonitorChild:
    """``smc-hil monitor`` as a child process of a ``hil`` run (after its embedded server):
    ``url`` once it serves the page, :meth:`stop` with the run. Its output: DIR/monitor.log."""

    def __init__(self, proc: subprocess.Popen, port: int) -> None:
        self.proc, self.port = proc, port
        self.url = f"http://{LOOPBACK}:{port}/"

    @classmethod
    def start(cls, run_toml: Path, out: Path) -> MonitorChild:
        port = free_port(LOOPBACK)
        cmd = [sys.executable, "-m", "smc_hil.cli", "monitor", *child_args(run_toml),
               "--port", str(port)]
        with open(out / "monitor.log", "wb") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)
        child = cls(proc, port)
        child._wait_serving(out / "monitor.log")
        return child

    def _wait_serving(self, log: Path) -> None:
        deadline = time.monotonic() + CHILD_START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise UserError(f"monitor exited with {self.proc.returncode}, see {log}")
            try:
                with socket.create_connection((LOOPBACK, self.port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        self.stop()
        raise UserError(f"monitor did not serve {self.url} within {CHILD_START_TIMEOUT_S} s")

    def stop(self) -> None:
        """SIGTERM, then kill after :data:`CHILD_STOP_TIMEOUT_S` (idempotent)."""
        if self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(CHILD_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


# -- command line ----------------------------------------------------------------------------------
EPILOG = """\
examples:
  smc-hil hil --config hil_configs/realtime.toml --monitor --out runs/rt   # hil starts it
  smc-hil monitor --config hil_configs/default.toml --set bus.channel=BUSDIR  # a running hil's bus
  smc-hil monitor --config hil_configs/vcan.toml --port 8080                # SocketCAN vcan0
the embedded bus of a running hil: DIR/can_server.log names it ("unix_dgram bus at BUSDIR"; the
hub's: "listening on ws://127.0.0.1:PORT/", then --set bus.embedded_server=hub --set bus.port=PORT).
The page: http://127.0.0.1:PORT/ (loopback only; --port 0 picks one).
[monitor] in the config (all optional): refresh_hz (20), window_s (10), load_window_s (0.1),
nice (10).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="HIL config of the bus (default hil_configs/default.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config or scenario key, e.g. bus.port=PORT (repeatable)")
    parser.add_argument("--port", type=int, default=0, metavar="PORT",
                        help="HTTP port of the page on 127.0.0.1 (0: pick a free one)")


def run(args: argparse.Namespace) -> int:

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: allowed 0 (pick one) to 65535")
    cfg = load_hil_config(args.config, args.set)
    scenario = load_run_scenario(cfg)
    run = RunConfig.of(cfg)
    monitor = Monitor(run, scenario)
    stop = threading.Event()
    server = make_server(monitor.store, page_html(monitor_settings(run)), args.port,
                         run.monitor.refresh_hz, stop)
    transport = open_transport(run.bus)
    # the unix bus's node holds 10 datagrams: its relay process takes them off (in realtime
    # once a period, at the loops' priority, no decoding); the decoding and the page run at
    # the nice increment and read the relay's buffer
    drained = DrainedBus(transport.bus, run.monitor.buffer_frames, *run.timing.passive_reader())
    _lower_priority(run.monitor.nice)
    try:
        return _serve(monitor, server, drained, stop)
    finally:
        drained.shutdown()
        transport.close()
        print(f"smc-hil monitor: {drained.stats()}", flush=True)


def _lower_priority(nice: int) -> None:
    """Yield the CPU to the realtime loop's processes (their nice value is untouched)."""
    try:
        os.nice(nice)
    except OSError:
        pass


def _serve(monitor: Monitor, server: ThreadingHTTPServer, transport,
           stop: threading.Event) -> int:
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    reader = threading.Thread(target=monitor.read, args=(transport, stop), name="bus-reader")
    web = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                           name="http", daemon=True)
    reader.start()
    web.start()
    print(f"smc-hil monitor: http://{LOOPBACK}:{server.server_address[1]}/ "
          f"({transport.channel_info}; Ctrl-C stops)", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        stop.set()
        reader.join()
        server.shutdown()
        server.server_close()
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0
