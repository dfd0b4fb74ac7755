"""Cross-process frame transports side by side, in one run (issue 21 item 1 / issue 16 item 4;
not a test).

Ping-pong between two processes: the pinger sends 2 frames, the ponger answers with 1 once it
has both (the shape of one smc-dbc cycle); round trip measured by the pinger, CPU per frame per
side (each side's CPU time over the frames it handled: 3 per round trip), the hub's CPU per
frame forwarded beside it. Unpaced (as fast as they go) and paced at 1 kHz (absolute deadlines).

- ``pipe``: os.pipe with 72-byte writes -- the floor (no CAN at all);
- ``unix``: the unix bus (bridge/can/unix_bus.py), through ``can.Message``;
- ``hub``: python-can-remote clients of the project's hub (bridge/can/can_hub.py).

Then, with ``--hil``, ``smc-hil hil --config hil_configs/realtime.toml --duration S`` on the unix
bus and on the hub, interleaved (``--repeats``): deadline misses, round trip p50/p99, controller
cycle CPU p50, outcome; and the ratios hub / unix.

``--floor``: only the wake-up floor of a realtime cycle (issue 21): two SCHED_FIFO processes
(realtime.toml's priority) over an AF_UNIX datagram socket pair, one paced at absolute
deadlines sending a 2-frame datagram, the other woken by it (select() + recv(), or a
non-blocking recv() first, as the unix bus does) answering with one frame: the thread CPU of
one cycle per side (what the controller's ``cycle_cpu`` counts, with no Python work in it)
and the round trip, at 1, 2 and 5 kHz.

Run: .venv/bin/python benchmarks/bench_transport.py [--n 3000] [--hil] [--duration 5] [--repeats 1]
     [--floor]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import can

from bridge.can.bus_config import BusConfig
from bridge.can.transport import EmbeddedServer, open_transport
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from smc_hil import CONFIG_DIR

REALTIME = CONFIG_DIR / "realtime.toml"
FRAME_BYTES = 72

#: The ponger: open the transport of argv[1] (argv[2] its address), answer every 2 frames with
#: one, stop at ID 0x7FF; print its CPU time [s] and the frames it handled.
PONGER = """
import os, sys, time
kind, where = sys.argv[1], sys.argv[2]
if kind == "pipe":
    rfd, wfd = map(int, where.split(","))
    print("ready", flush=True)
    t0, n = time.process_time(), 0
    while True:
        a = os.read(rfd, 72); b = os.read(rfd, 72); n += 2
        if a[0] == 0xFF:
            break
        os.write(wfd, a); n += 1
else:  # here, not above: the pipe floor loads no CAN library
    import can
    from bridge.can.bus_config import BusConfig
    from bridge.can.transport import open_transport
    if kind == "unix":
        bus = can.Bus(interface="unix_dgram", channel=where)
    else:
        bus = open_transport(BusConfig("embedded", port=int(where)))
    print("ready", flush=True)
    reply = can.Message(arbitration_id=0x200, data=bytes(8), is_extended_id=False)
    t0, n = time.process_time(), 0
    while True:
        a = bus.recv(30); b = bus.recv(30); n += 2
        if a.arbitration_id == 0x7FF:
            break
        bus.send(reply); n += 1
    bus.shutdown()
print(time.process_time() - t0, n, flush=True)
"""


#: The wake-up floor (issue 21): the two sides of one smc-dbc cycle with nothing but the system
#: calls. argv: role (pacer|echo), socket fd, SCHED_FIFO priority, cycles, period [ns], mode:
#: ``select`` (the echo waits in select() then recv(); the pacer waits for the answer in
#: select(), so the echo's send wakes it), ``try`` (the echo tries a non-blocking recv() first
#: and selects on EAGAIN, as the unix bus's recv_datagram), ``timer`` (as select, but the
#: pacer sleeps to 0.7 of the period and then reads: the echo's send wakes nobody). The pacer
#: sends a 2-frame datagram (176 bytes) at absolute deadlines; the echo answers each with one
#: frame (88 bytes) stamped with its send time (CLOCK_MONOTONIC, one clock for both). Both
#: print, as JSON, their thread CPU per cycle [ns] (end of one cycle to the end of the next:
#: what the controller's cycle_cpu counts) and the pacer the round trip to the answer's send
#: stamp and to its own receive [ns].
WAKEUP = """
import json, os, select, socket, struct, sys, time
role, fd, prio, n, period, mode = sys.argv[1], *map(int, sys.argv[2:6]), sys.argv[6]
s = socket.socket(fileno=fd)
s.setblocking(False)
if prio > 0:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError:
        pass
out, pdu, answer, clock, now = bytearray(4096), bytes(176), bytearray(88), time.thread_time_ns, time.perf_counter_ns
stamp = struct.Struct("=q")

def receive(timeout):
    if mode == "try":
        try:
            return s.recv_into(out)
        except BlockingIOError:
            pass
    select.select([s], [], [], timeout)
    return s.recv_into(out)

cpu, rtt, sent = [], [], []
print("ready", flush=True)
if role == "echo":
    c0 = clock()
    for _ in range(n + 50):
        receive(1.0)
        stamp.pack_into(answer, 0, now())
        s.send(answer)
        c1 = clock()
        cpu.append(c1 - c0)
        c0 = c1
else:
    start = now() + 50_000_000
    c0 = clock()
    for k in range(n + 50):
        delay = start + k * period - now()
        if delay > 0:
            time.sleep(delay / 1e9)
        t0 = now()
        s.send(pdu)
        if mode == "timer":
            delay = t0 + round(0.7 * period) - now()
            if delay > 0:
                time.sleep(delay / 1e9)
            try:
                s.recv_into(out)
            except BlockingIOError:
                receive(1.0)
        else:
            receive(1.0)
        rtt.append(now() - t0)
        sent.append(stamp.unpack_from(out)[0] - t0)
        c1 = clock()
        cpu.append(c1 - c0)
        c0 = c1
print(json.dumps({"cpu": cpu[50:], "rtt": rtt[50:], "sent": sent[50:]}), flush=True)
"""


def _q(values: list[int], q: float) -> float:
    """Quantile ``q`` (0-1) of ``values`` [ns] in us."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] / 1e3 if ordered else float("nan")


def wakeup_floor(n: int, rate_hz: float, mode: str, priority: int) -> dict:
    """The bare wake-up + recv + send of one cycle at ``rate_hz`` between two SCHED_FIFO
    processes over an AF_UNIX datagram socket pair (the unix bus's kind of socket)."""
    pair = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    procs = {}
    try:
        for role, sock in (("echo", pair[1]), ("pacer", pair[0])):
            procs[role] = subprocess.Popen(
                [sys.executable, "-c", WAKEUP, role, str(sock.fileno()), str(priority), str(n),
                 str(round(1e9 / rate_hz)), mode], stdout=subprocess.PIPE, text=True,
                pass_fds=(sock.fileno(),))
            assert procs[role].stdout.readline() == "ready\n"
        got = {role: json.loads(p.communicate(timeout=60 + 2 * n / rate_hz)[0])
               for role, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        for sock in pair:
            sock.close()
    return {"floor": f"wake-up {mode}", "rate_hz": rate_hz,
            "echo_cpu_p50_us": _q(got["echo"]["cpu"], 0.5), "echo_cpu_p99_us": _q(got["echo"]["cpu"], 0.99),
            "pacer_cpu_p50_us": _q(got["pacer"]["cpu"], 0.5),
            "answer_sent_p50_us": _q(got["pacer"]["sent"], 0.5),
            "answer_sent_p99_us": _q(got["pacer"]["sent"], 0.99),
            "rtt_p50_us": _q(got["pacer"]["rtt"], 0.5), "rtt_p99_us": _q(got["pacer"]["rtt"], 0.99)}


def proc_cpu_s(pid: int) -> float:
    """utime + stime of a process [s] (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Pinger:
    """The pinger's side of one transport (in this process)."""

    def __init__(self, kind: str, where: str, fds=None) -> None:
        self.kind = kind
        if kind == "pipe":
            self.wfd, self.rfd = fds
            return
        if kind == "unix":
            self.bus = can.Bus(interface="unix_dgram", channel=where)
        else:
            self.bus = open_transport(BusConfig("embedded", port=int(where)))
        self.msgs = [can.Message(arbitration_id=0x100 + i, data=bytes(8), is_extended_id=False)
                     for i in range(2)]
        self.stop_msg = can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)

    def round_trip(self) -> None:
        if self.kind == "pipe":
            os.write(self.wfd, bytes(FRAME_BYTES)), os.write(self.wfd, bytes(FRAME_BYTES))
            os.read(self.rfd, FRAME_BYTES)
            return
        self.bus.send(self.msgs[0]), self.bus.send(self.msgs[1])
        assert self.bus.recv(30) is not None

    def stop(self) -> None:
        if self.kind == "pipe":
            os.write(self.wfd, b"\xff" * FRAME_BYTES), os.write(self.wfd, b"\xff" * FRAME_BYTES)
            return
        self.bus.send(self.stop_msg), self.bus.send(self.stop_msg)
        self.bus.shutdown()


def ping_pong(kind: str, n: int, period_s: float | None, hub=None) -> dict:
    """n round trips over ``kind``; paced every ``period_s`` [s] if given."""
    with tempfile.TemporaryDirectory(prefix="bench-bus-") as tmp:  # the unix bus's directory
        return _ping_pong(kind, n, period_s, hub, tmp)


def _ping_pong(kind: str, n: int, period_s: float | None, hub, tmp: str) -> dict:
    fds, pass_fds = None, ()
    if kind == "pipe":
        to_pong, from_pong = os.pipe(), os.pipe()
        where, fds = f"{to_pong[0]},{from_pong[1]}", (to_pong[1], from_pong[0])
        pass_fds = (to_pong[0], from_pong[1])
    else:
        where = os.path.join(tmp, "bus") if kind == "unix" else str(hub.port)
    ponger = subprocess.Popen([sys.executable, "-c", textwrap.dedent(PONGER), kind, where],
                              stdout=subprocess.PIPE, text=True, pass_fds=pass_fds)
    assert ponger.stdout.readline() == "ready\n"
    pinger = Pinger(kind, where, fds)
    for _ in range(50):  # warm-up
        pinger.round_trip()
    hub_cpu0 = proc_cpu_s(hub.proc.pid) if hub else 0.0
    rtts, cpu0, start = [], time.thread_time(), time.perf_counter()
    for i in range(n):
        if period_s:
            _sleep_until(start + i * period_s)
        t = time.perf_counter()
        pinger.round_trip()
        rtts.append(time.perf_counter() - t)
    cpu = time.thread_time() - cpu0
    hub_cpu = proc_cpu_s(hub.proc.pid) - hub_cpu0 if hub else None
    pinger.stop()
    pong_cpu, pong_frames = ponger.communicate(timeout=60)[0].split()
    rtts.sort()
    frames = 3 * n  # per side
    return {"transport": kind, "paced_hz": round(1 / period_s) if period_s else None,
            "rtt_p50_us": 1e6 * rtts[n // 2], "rtt_p99_us": 1e6 * rtts[int(0.99 * n)],
            "ping_cpu_per_frame_us": 1e6 * cpu / frames,
            "pong_cpu_per_frame_us": 1e6 * float(pong_cpu) / int(pong_frames),
            "hub_cpu_per_frame_us": None if hub_cpu is None else 1e6 * hub_cpu / frames}


def _sleep_until(t: float) -> None:
    delay = t - time.perf_counter()
    if delay > 0:
        time.sleep(delay)


def hil(duration_s: float, server: str) -> dict:
    with tempfile.TemporaryDirectory() as out:
        proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config",
                               str(REALTIME), "--duration", str(duration_s), "--out", out,
                               "--set", f"bus.embedded_server={server}"],
                              capture_output=True, text=True)
        path = Path(out) / "metrics.json"
        m = json.loads(path.read_text()) if path.is_file() else {}
    t = m.get("timing", {})
    p = lambda d, k: (d or {}).get(k)  # noqa: E731
    return {"server": server, "exit": proc.returncode, "misses": t.get("deadline_misses"),
            "cycles": t.get("cycles"), "rtt_p50_us": p(t.get("round_trip_us"), "p50_us"),
            "rtt_p99_us": p(t.get("round_trip_us"), "p99_us"),
            "ctrl_cycle_cpu_p50_us": p(t.get("controller_cycle_cpu_us"), "p50_us"),
            "outcome": m.get("outcome", {}).get("status")}


def _fmt(row: dict) -> str:
    return "  ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                     for k, v in row.items())


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=3000, help="round trips per row")
    parser.add_argument("--hil", action="store_true", help="also realtime hil runs")
    parser.add_argument("--duration", type=float, default=5.0, help="s per hil run")
    parser.add_argument("--repeats", type=int, default=1, help="interleaved hil runs each")
    parser.add_argument("--floor", action="store_true",
                        help="only the wake-up floor: select+recv+send between two SCHED_FIFO "
                             "processes, paced at 1, 2 and 5 kHz")
    args = parser.parse_args()
    if args.floor:
        priority = RunConfig.of(load_hil_config(str(REALTIME), [])).timing.realtime_priority
        for rate in (1000.0, 2000.0, 5000.0):
            for mode in ("select", "try", "timer"):
                print(_fmt(wakeup_floor(args.n, rate, mode, priority)), flush=True)
        print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        return 0
    rows = []
    with EmbeddedServer(kind="hub") as hub:
        for period in (None, 1e-3):
            for kind in ("pipe", "unix", "hub"):
                rows.append(ping_pong(kind, args.n, period, hub if kind == "hub" else None))
                print(_fmt(rows[-1]), flush=True)
    for period in (None, 1000):
        by = {r["transport"]: r for r in rows if r["paced_hz"] == period}
        print(f"ratios ({'unpaced' if period is None else 'paced 1 kHz'}): round trip p50 "
              f"hub/unix {by['hub']['rtt_p50_us'] / by['unix']['rtt_p50_us']:.2f}, "
              f"unix/pipe {by['unix']['rtt_p50_us'] / by['pipe']['rtt_p50_us']:.2f}; CPU per "
              f"frame (ping side) hub/unix "
              f"{by['hub']['ping_cpu_per_frame_us'] / by['unix']['ping_cpu_per_frame_us']:.2f}"
              f" (+ hub {by['hub']['hub_cpu_per_frame_us']:.1f} us)")
    if args.hil:
        runs = {"unix": [], "hub": []}
        for _ in range(args.repeats):
            for server in runs:
                runs[server].append(hil(args.duration, server))
                print(_fmt(runs[server][-1]), flush=True)
        med = {s: {k: statistics.median([r[k] for r in rs if r[k] is not None] or [float("nan")])
                   for k in ("rtt_p50_us", "rtt_p99_us", "ctrl_cycle_cpu_p50_us", "misses")}
               for s, rs in runs.items()}
        for k in ("rtt_p50_us", "rtt_p99_us", "ctrl_cycle_cpu_p50_us"):
            print(f"hil realtime {k}: unix {med['unix'][k]:.0f}, hub {med['hub'][k]:.0f}, "
                  f"hub/unix {med['hub'][k] / med['unix'][k]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
