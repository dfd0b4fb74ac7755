"""The floor of the CiA 402 master's cycle on this machine, in thread CPU (issue 21 item 5; a
measurement tool, not a test).

What does "one wake-up, read the TPDOs, send SYNC + RPDOs" cost here in the master's thread CPU,
with nothing of the project in the way? Two processes on AF_UNIX datagram sockets (the unix
bus's transport), both SCHED_FIFO at hil_configs/cia402-sim.toml's priority where permitted, and
a passive third node that empties its socket once a millisecond (the trace's relay, which is
also sent every frame). The *master* sleeps until each absolute deadline (1 kHz, the spin of
the config), then:

- ``merged``: one datagram (2 RPDOs + SYNC, 88 bytes a frame as the unix bus) to the cell and
  one to the passive node, then ``select`` + ``recv_into`` of the cell's answer (5 TPDOs, one
  datagram);
- ``apart``: the SYNC alone, the answer, then the RPDOs (each to both peers): the cell is
  woken twice a cycle, as the master did before this change.

The *cell* waits in ``select``, takes every datagram waiting, and answers each SYNC with one
datagram of 5 frames to both peers. Reported per variant: the master's thread CPU per cycle
(p50/p90, the pacing wait excluded) split into its sends and its wait+receive, and the cell's
thread CPU per cycle. Then in-process costs of single system calls in thread CPU (no peer
woken): a send, a failed non-blocking ``recv``, ``select`` with timeout 0, a ``recv_into``.

Run: .venv/bin/python benchmarks/floor_cia402_cycle.py [--duration S] [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bridge.core.cycle_engine import CycleEngine, set_realtime_priority

FRAME_BYTES = 88  # struct canfd_frame + the unix bus's trailer (bridge/can/unix_bus.py DATAGRAM)
PRIORITY = 10  # hil_configs/cia402-sim.toml realtime_priority
PERIOD_S, SPIN_S = 1e-3, 2e-4
VARIANTS = ("merged", "apart")


def _socket(path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    return sock


def _peer(path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.connect(str(path))
    return sock


def _send_all(peers: list[socket.socket], data: bytes) -> None:
    for peer in peers:
        try:
            peer.send(data, socket.MSG_DONTWAIT)
        except BlockingIOError:  # a full queue misses the frame, as on the unix bus
            pass


def cell(directory: Path, cycles: int) -> dict:
    """Answer every SYNC (a datagram whose last frame starts with byte 1) with 5 frames to
    the master and the passive node; thread CPU per answered cycle."""
    sock = _socket(directory / "cell")
    (directory / "cell.ready").touch()
    while not (directory / "master").exists():
        time.sleep(0.001)
    peers = [_peer(directory / "passive"), _peer(directory / "master")]
    answer, buf = bytes(5 * FRAME_BYTES), bytearray(8 * FRAME_BYTES)
    cpu = np.zeros(cycles, dtype=np.int64)
    n = 0
    while n < cycles:
        t0 = time.thread_time_ns()
        if not select.select([sock], [], [], 1.0)[0]:
            break
        got = sock.recv_into(buf)
        if buf[got - FRAME_BYTES] == 1:  # the datagram ends with a SYNC
            _send_all(peers, answer)
            cpu[n] = time.thread_time_ns() - t0
            n += 1
    return {"cell_cpu_ns": cpu[:n].tolist()}


def passive(directory: Path, seconds: float) -> dict:
    """Empty the socket once a millisecond (the trace relay on its timer)."""
    sock = _socket(directory / "passive")
    sock.setblocking(False)
    (directory / "passive.ready").touch()
    buf, end = bytearray(8 * FRAME_BYTES), time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(PERIOD_S)
        try:
            while True:
                sock.recv_into(buf)
        except BlockingIOError:
            pass
    return {}


def master(directory: Path, cycles: int, variant: str) -> dict:
    sock = _socket(directory / "master")
    peers = [_peer(directory / "passive"), _peer(directory / "cell")]
    sync, rpdos = b"\x01" + bytes(FRAME_BYTES - 1), bytes(2 * FRAME_BYTES)
    merged = rpdos + sync  # RPDOs first, then the SYNC (bus order)
    buf = bytearray(8 * FRAME_BYTES)
    send_ns, wait_ns, total_ns = (np.zeros(cycles, dtype=np.int64) for _ in range(3))
    engine = CycleEngine(PERIOD_S, SPIN_S, PERIOD_S / 2, cycles + 1)
    engine.start()
    try:
        for k in range(cycles):
            engine.wait(k + 1)
            t0 = time.thread_time_ns()
            _send_all(peers, merged if variant == "merged" else sync)
            t1 = time.thread_time_ns()
            if select.select([sock], [], [], 0.05)[0]:
                sock.recv_into(buf)
            t2 = time.thread_time_ns()
            if variant == "apart":
                _send_all(peers, rpdos)
            t3 = time.thread_time_ns()
            send_ns[k], wait_ns[k], total_ns[k] = (t1 - t0) + (t3 - t2), t2 - t1, t3 - t0
    finally:
        engine.stop()
    return {"master_cpu_ns": total_ns.tolist(), "send_ns": send_ns.tolist(),
            "wait_recv_ns": wait_ns.tolist(), "late": engine.late, "skipped": engine.skipped}


def syscall_costs(n: int = 20000) -> dict[str, float]:
    """Thread CPU of single calls, in this process, no peer woken [us]."""
    with tempfile.TemporaryDirectory() as tmp:
        rx = _socket(Path(tmp) / "rx")
        rx.setblocking(False)
        tx = _peer(Path(tmp) / "rx")
        data, buf = bytes(3 * FRAME_BYTES), bytearray(8 * FRAME_BYTES)

        def failed_recv() -> None:
            try:
                rx.recv_into(buf)
            except BlockingIOError:
                pass

        def send_recv() -> None:
            tx.send(data, socket.MSG_DONTWAIT)
            rx.recv_into(buf)

        calls = {"failed non-blocking recv_into (+ the exception)": failed_recv,
                 "select, timeout 0, nothing waiting": lambda: select.select([rx], [], [], 0),
                 "send of 3 frames + recv_into of them (a pair)": send_recv,
                 "thread_time_ns (the clock of these brackets)": time.thread_time_ns}
        out = {}
        for name, call in calls.items():
            t0 = time.thread_time_ns()
            for _ in range(n):
                call()
            out[name] = (time.thread_time_ns() - t0) / n / 1e3
        rx.close()
        tx.close()
    return out


def _child(role: str, directory: Path, cycles: int, variant: str, out: Path) -> None:
    fifo = set_realtime_priority(PRIORITY)
    result = {"cell": lambda: cell(directory, cycles),
              "passive": lambda: passive(directory, cycles * PERIOD_S + 5.0),
              "master": lambda: master(directory, cycles, variant)}[role]()
    out.write_text(json.dumps({**result, "sched_fifo": fifo}))


def one_run(cycles: int, variant: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        me = [sys.executable, __file__, "--child"]
        procs = {}
        for role in ("passive", "cell"):
            procs[role] = subprocess.Popen([*me, role, tmp, str(cycles), variant])
            while not (d / f"{role}.ready").exists():
                time.sleep(0.01)
        procs["master"] = subprocess.Popen([*me, "master", tmp, str(cycles), variant])
        for proc in procs.values():
            proc.wait()
        return {role: json.loads((d / f"{role}.json").read_text())
                for role in ("master", "cell") if (d / f"{role}.json").is_file()}


def p(values: list[int], q: float) -> float:
    return float(np.percentile(values, q)) / 1e3 if values else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=5.0, help="seconds per run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs per variant")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        role, directory, cycles, variant = args.child
        _child(role, Path(directory), int(cycles), variant, Path(directory) / f"{role}.json")
        return 0
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    cycles = round(args.duration / PERIOD_S)
    rows: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    for _ in range(args.repeats):
        for variant in VARIANTS:
            run = one_run(cycles, variant)
            m, c = run["master"], run.get("cell", {})
            rows[variant].append({
                "master p50": p(m["master_cpu_ns"], 50), "master p90": p(m["master_cpu_ns"], 90),
                "sends p50": p(m["send_ns"], 50), "wait+recv p50": p(m["wait_recv_ns"], 50),
                "cell p50": p(c.get("cell_cpu_ns", []), 50), "late": m["late"],
                "skipped": m["skipped"], "fifo": m["sched_fifo"]})
    for variant, runs in rows.items():
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0] if k != "fifo"}
        print(f"{variant:6s}: master thread CPU per cycle p50 {med['master p50']:.1f} us (p90 "
              f"{med['master p90']:.1f}; sends {med['sends p50']:.1f}, wait+recv "
              f"{med['wait+recv p50']:.1f}), cell per cycle p50 {med['cell p50']:.1f} us, late "
              f"{med['late']:.0f} skipped {med['skipped']:.0f} (medians of {len(runs)}; SCHED_FIFO "
              f"{all(r['fifo'] for r in runs)})")
    for name, us in syscall_costs().items():
        print(f"single call: {name}: {us:.2f} us")
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
