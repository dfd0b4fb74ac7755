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
- cia402: cycles counted by SYNC as ``hil`` does (:class:`bridge.cia402.run_view.Cia402RunView`);
  TPDO 1/2 of both drives and the force sensor scaled by ``[cia402]`` (:mod:`bridge.cia402.
  scaling`, the mapping the master configures, objects typed by the generic 402 dictionary),
  u1, u2 from the RPDOs' target torques through the allocation (11). CANopen has no E2E: the
  rejects plotted are short PDOs.
- Not on the bus: q1_ref, lambda_ref and the sliding outputs s1, s2. They are computed by a
  shadow copy of the scenario's controller (``controller.scenario.make_controller``) stepped on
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
import struct
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Iterable, Mapping
from urllib.parse import parse_qs, urlparse

import can

from bridge.can import codec as cc
from bridge.can import wire_time
from bridge.core.cycle import CommandRing, cycle_time_s, period_s, unwrap_next
from smc_hil.errors import UserError

PAGE = Path(__file__).with_name("monitor_page.html")
LOOPBACK = "127.0.0.1"
#: ``[monitor]`` keys absent from the config take these values (the schema says so too).
DEFAULTS = {"refresh_hz": 20.0, "window_s": 10.0, "load_window_s": 0.1, "nice": 10}
#: One row per cycle, in this order (JSON lists; null = not known).
CYCLE_COLUMNS = ("k", "t", "q1", "q1_ref", "lambda", "lambda_ref", "u1", "u2", "s1", "s2",
                 "late_us", "resp_us")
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


def monitor_settings(cfg: Mapping) -> dict:
    """``[monitor]`` of a checked config with the defaults of absent keys."""
    return {**DEFAULTS, **(cfg.get("monitor") or {})}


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


# -- signals not on the bus ---------------------------------------------------------------------
class Shadow:
    """A copy of the scenario's controller stepped on the decoded measurements: the signals
    the bus does not carry (s1, s2, q1_ref, lambda_ref); its commands are discarded."""

    def __init__(self, scenario) -> None:
        from controller.scenario import make_controller
        self.ctrl = make_controller(scenario)
        self.names = tuple(self.ctrl.measurement_names)
        self.initial = self.ctrl.initial_command()

    def step(self, t: float, meas: Mapping[str, float], dt: float) -> dict[str, float]:
        self.ctrl.step(t, meas, dt)
        return self.ctrl.signals()


def _cycle_row(k: int, t: float, meas: Mapping, sig: Mapping, cmd: Mapping | None,
               late_us: float | None, resp_us: float | None) -> list:
    cmd = cmd or {}
    return [k, t, meas.get("q1"), sig.get("q1_ref"), meas.get("lambda"), sig.get("lambda_ref"),
            cmd.get("u1"), cmd.get("u2"), sig.get("s1"), sig.get("s2"), late_us, resp_us]


class Lateness:
    """Bus time stamp of cycle k against the ideal grid k * period, anchored at the earliest
    phase seen (so the figure is >= 0 once the anchor settled) [us]; None in lockstep."""

    def __init__(self, period_s: float, realtime: bool) -> None:
        self.period_s, self.realtime = period_s, realtime
        self.anchor = math.inf

    def of(self, k: int, stamp: float) -> float | None:
        if not self.realtime:
            return None
        phase = stamp - cycle_time_s(k, self.period_s)
        self.anchor = min(self.anchor, phase)
        return (phase - self.anchor) * 1e6


# -- smc-dbc ------------------------------------------------------------------------------------
class DbcDecoder:
    """smc-dbc frames to cycle rows (see the module doc). :meth:`on_frame` returns the row of
    the previous cycle once the next measurement arrives (its command is then known)."""

    def __init__(self, cfg: dict, scenario) -> None:
        self.codec = cc.Codec(cfg["_dbc_path"], fd=cfg["bus"]["fd"])
        self.pdu = self.codec.measurement_pdu
        self.head_id = self.codec.frame(self.pdu).frame_id
        self.cmd_id = self.codec.frame(cc.COMMAND).frame_id
        self.period_s = period_s(cfg["timing"]["rate_hz"])
        self.lateness = Lateness(self.period_s, cfg["timing"]["mode"] == "realtime")
        self.shadow = Shadow(scenario)
        carried = set(self.codec.payload_names(self.pdu))
        self.echoed = tuple(n for n in self.shadow.names if n not in carried)
        cmd_names = self.codec.payload_names(cc.COMMAND)
        initial = self.codec.quantize_command(
            {n: self.shadow.initial.get(n, 0.0) for n in cmd_names})
        # commands seen, by counter; one not seen is the initial one, so that a monitor
        # joining late does not poison the shadow's integrals
        self.sent = CommandRing(cmd_names, initial, unseen=initial)
        self.k = -1
        self.k_exact = False  # saw the plant's RUNNING status at cycle 0 before measurements
        self.k_joined: int | None = None  # not exact: the first (counter-valued) k seen
        self.pending: list | None = None
        self.pending_counter = -1  # E2E counter of the pending row's cycle
        self.pending_stamp = 0.0
        self._values: dict = {}

    def rejected(self) -> dict[str, int]:
        return self.codec.rejected()

    def on_frame(self, msg: can.Message, stamp: float) -> list | None:
        fid = msg.arbitration_id
        newest = self.codec.counter_of(msg) if fid in (self.head_id, self.cmd_id) else None
        values = self._values
        values.clear()
        name = self.codec.decode_into(msg, values, newest=newest)
        if name == self.pdu:
            return self._measurement(values, self.codec.counter_of(msg), stamp)
        if name == cc.COMMAND:
            self._command(values, self.codec.counter_of(msg), stamp)
        elif name == cc.PLANT_STATUS and self.k < 0 and values.get("cycle_index") == 0:
            self.k_exact = True
        return None

    def flush(self) -> list | None:
        """The pending row (no next measurement came: end of the run or a pause)."""
        row, self.pending = self.pending, None
        return row

    def _measurement(self, values: dict, counter: int, stamp: float) -> list | None:
        k = unwrap_next(counter, self.k)  # the first PDU seen (self.k = -1): k = its counter
        self.k = k
        meas = {n: float(values[n]) for n in self.shadow.names if n not in self.echoed}
        if self.echoed:
            acted = self.sent.acted(self.codec.echo_name(values[cc.ECHO_CODE]),
                                    int(values[cc.ECHO_COUNTER]))
            meas.update({n: acted[n] for n in self.echoed})
        meas.setdefault("lambda", float(values.get("lambda", math.nan)))
        if self.k_exact:
            shown_k, t = k, cycle_time_s(k, self.period_s)
            sig = self.shadow.step(t, meas, self.period_s)
        else:  # joined late: t_k unknown, so no references and no s (never a wrong value)
            self.k_joined = k if self.k_joined is None else self.k_joined
            shown_k, t, sig = None, cycle_time_s(k - self.k_joined, self.period_s), {}
        row = self.flush()
        self.pending = _cycle_row(shown_k, t, meas, sig, None,
                                  self.lateness.of(k, stamp), None)
        self.pending_counter, self.pending_stamp = counter, stamp
        return row

    def _command(self, values: dict, counter: int, stamp: float) -> None:
        cmd = {n: float(v) for n, v in values.items()}
        self.sent.record(counter, cmd)
        row = self.pending
        if row is not None and self.pending_counter == counter and row[6] is None:
            row[6], row[7] = cmd.get("u1"), cmd.get("u2")
            row[11] = (stamp - self.pending_stamp) * 1e6


# -- cia402 -------------------------------------------------------------------------------------
class Cia402Decoder:
    """cia402 frames to cycle rows: one row per SYNC once the drives are enabled, with the
    TPDOs and RPDOs seen since the previous SYNC (see the module doc)."""

    def __init__(self, cfg: dict, scenario) -> None:
        from bridge.cia402 import od
        from bridge.cia402.run_view import Cia402RunView
        from bridge.cia402.scaling import Allocation, AxisScaling, SensorScaling

        c = cfg["cia402"]
        self.view = Cia402RunView(cfg)
        self.period_s = period_s(cfg["timing"]["rate_hz"])
        self.lateness = Lateness(self.period_s, cfg["timing"]["mode"] == "realtime")
        self.shadow = Shadow(scenario)
        self.allocation = Allocation(c["allocation"]["gamma"])
        self.measure_map = dict(c["measurements"])
        self.axes = {n: AxisScaling.from_config(c["drives"][n]) for n in ("x", "y")}
        self.sensor = SensorScaling(c["sensor"]["counts_per_N"], c["sensor"]["direction"])
        self.handlers: dict[int, tuple] = {}
        for name in ("x", "y"):
            nid = c["drives"][name]["node_id"]
            layouts = _pdo_layouts(od.drive_od(nid))
            self.handlers[od.TPDO1_BASE + nid] = (self._tpdo1, name, layouts["tpdo1"])
            self.handlers[od.TPDO1_BASE + 0x100 + nid] = (self._tpdo2, name, layouts["tpdo2"])
            self.handlers[od.RPDO1_BASE + nid] = (self._rpdo1, name, layouts["rpdo1"])
        s = c["sensor"]
        if s["mode"] == "tpdo":
            fmt = _struct_of(od.sensor_od(s["node_id"])[s["object_index"]])
            self.handlers[od.TPDO1_BASE + s["node_id"]] = (self._force, "sensor", fmt)
        else:
            self.handlers[s["frame_cob_id"]] = (self._force, "sensor", struct.Struct("<i"))
        self.sync_id = od.SYNC_COB_ID
        self.raw: dict[str, float] = {}
        self.torque_cmd: dict[str, float] = {}
        self.short_pdos = 0
        self.sync_stamp: float | None = None
        self.rpdo_stamp: float | None = None
        self.k_exact = True  # SYNCs are counted from the drives' enabling on

    def rejected(self) -> dict[str, int]:
        return {"short_pdo": self.short_pdos}

    def on_frame(self, msg: can.Message, stamp: float) -> list | None:
        cob = msg.arbitration_id
        if cob == self.sync_id and not msg.is_remote_frame:
            was_released, k_before = self.view.released, self.view.k
            self.view.on_frame(msg)
            row = self._row(k_before, stamp) if was_released else None
            self.sync_stamp, self.rpdo_stamp = stamp, None
            return row
        self.view.on_frame(msg)
        handler = self.handlers.get(cob)
        if handler is not None:
            fn, name, layout = handler
            try:
                fn(name, layout.unpack_from(bytes(msg.data)), stamp)
            except struct.error:
                self.short_pdos += 1
        return None

    def flush(self) -> list | None:
        return None  # a row is complete only at the next SYNC

    def _tpdo1(self, name: str, raw: tuple, stamp: float) -> None:  # statusword, torque actual
        self.raw[f"{name}.torque"] = self.axes[name].permille_to_force(raw[1])

    def _tpdo2(self, name: str, raw: tuple, stamp: float) -> None:  # position, velocity actual
        self.raw[f"{name}.position"] = self.axes[name].counts_to_position(raw[0])
        self.raw[f"{name}.velocity"] = self.axes[name].units_to_velocity(raw[1])

    def _rpdo1(self, name: str, raw: tuple, stamp: float) -> None:  # controlword, target torque
        self.torque_cmd[name] = self.axes[name].permille_to_force(raw[1])
        self.rpdo_stamp = stamp

    def _force(self, name: str, raw: tuple, stamp: float) -> None:
        self.raw["sensor.force"] = self.sensor.counts_to_force(raw[0])

    def _row(self, k: int, stamp: float) -> list | None:
        """Cycle k = the SYNC before this one: y(t_k) from its TPDOs, u_k from its RPDOs."""
        raw = dict(self.raw)
        if {"x.torque", "y.torque"} <= raw.keys():
            raw.update({f"allocation.{n}": v for n, v in self.allocation.inputs(
                {a: raw[f"{a}.torque"] for a in self.axes}).items()})
        meas = {n: raw[src] for n, src in self.measure_map.items() if src in raw}
        if not set(self.shadow.names) <= meas.keys():
            return None  # not every measurement seen yet
        t = cycle_time_s(k, self.period_s)
        sig = self.shadow.step(t, meas, self.period_s)
        cmd = (self.allocation.inputs(self.torque_cmd) if len(self.torque_cmd) == 2 else None)
        resp = (None if self.rpdo_stamp is None or self.sync_stamp is None
                else (self.rpdo_stamp - self.sync_stamp) * 1e6)
        late = self.lateness.of(k, self.sync_stamp) if self.sync_stamp is not None else None
        return _cycle_row(k, t, meas, sig, cmd, late, resp)


def _struct_of(var) -> struct.Struct:
    from canopen.objectdictionary import ODVariable
    return struct.Struct("<" + ODVariable.STRUCT_TYPES[var.data_type].format.lstrip("<"))


def _pdo_layouts(od_) -> dict[str, struct.Struct]:
    """The byte layouts of the PDOs the master maps (bridge.cia402.master.DriveAxis.configure)."""
    maps = {"rpdo1": (0x6040, 0x6071), "tpdo1": (0x6041, 0x6077), "tpdo2": (0x6064, 0x606C)}
    return {name: struct.Struct("<" + "".join(_struct_of(od_[i]).format.lstrip("<")
                                              for i in idx)) for name, idx in maps.items()}


# -- the monitor ----------------------------------------------------------------------------------
DECODERS = {"smc-dbc": DbcDecoder, "cia402": Cia402Decoder}


class Monitor:
    """Frames in (from the bus or any iterable), rows into a :class:`Store`."""

    def __init__(self, cfg: dict, scenario) -> None:
        settings = monitor_settings(cfg)
        self.decoder = DECODERS[cfg["bus"]["protocol"]](cfg, scenario)
        bus = cfg["bus"]
        self.load = BusLoad(settings["load_window_s"], bus["bitrate"], bus["fd"],
                            bus["data_bitrate"])
        rate = cfg["timing"]["rate_hz"]
        keep = max(1, math.ceil(settings["window_s"] * rate))
        windows = max(1, math.ceil(settings["window_s"] / settings["load_window_s"]) + 1)
        self.store = Store(keep, windows, self._info(cfg, scenario, settings))
        self.last_t = 0.0

    @staticmethod
    def _info(cfg: dict, scenario, settings: dict) -> dict:
        names = {"smc-dbc": "smc-dbc (hil_configs/" + cfg["bus"]["dbc"] + ")",
                 "cia402": "cia402 (PDOs scaled by [cia402])"}
        return {"protocol": names[cfg["bus"]["protocol"]], "mode": cfg["timing"]["mode"],
                "transport": cfg["bus"]["transport"], "rate_hz": cfg["timing"]["rate_hz"],
                "scenario": scenario.name, "refresh_hz": settings["refresh_hz"],
                "window_s": settings["window_s"], "load_window_s": settings["load_window_s"],
                "bitrate": cfg["bus"]["bitrate"], "cycle_columns": CYCLE_COLUMNS,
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
        """Reader thread: frames from ``transport`` until ``stop`` or the bus closes."""
        self.store.set_status(bus="listening")
        try:
            while not stop.is_set():
                msg = transport.recv(RECV_TIMEOUT_S)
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
    def start(cls, run_toml: Path, out: Path) -> "MonitorChild":
        from bridge.hil.hil_config import child_args
        from bridge.can.transport import free_port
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
    from bridge.hil.hil_config import load_hil_config, load_run_scenario
    from bridge.can.transport import open_transport

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: allowed 0 (pick one) to 65535")
    cfg = load_hil_config(args.config, args.set)
    scenario = load_run_scenario(cfg)
    settings = monitor_settings(cfg)
    monitor = Monitor(cfg, scenario)
    stop = threading.Event()
    server = make_server(monitor.store, page_html(settings), args.port, settings["refresh_hz"],
                         stop)
    transport = open_transport(cfg["bus"])
    _lower_priority(settings["nice"])
    return _serve(monitor, server, transport, stop)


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
          f"({transport.kind} {transport.channel}; Ctrl-C stops)", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        stop.set()
        reader.join()
        transport.close()
        server.shutdown()
        server.server_close()
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0
