"""Realtime HIL against its floor, in one sitting (issues 9 and 21; a benchmark, not a test).

Measured, ``--repeats`` (default 3) interleaved runs of ``--duration`` s (default 10) each, the
medians printed, every row beside the floor of the same sitting and the load average:
- the floor: the bare pacing loop of :class:`bridge.core.cycle_engine.CycleEngine` with the settings
  of hil_configs/realtime.toml (same spin, SCHED_FIFO priority), doing nothing in its cycles, at
  each rate measured below; and the wake-up floor of a cycle at 1 kHz (bench_transport.py
  ``--floor``: select + recv + send between two SCHED_FIFO processes, nothing else): the thread
  CPU of its woken side, what the controller's cycle CPU is compared with, and its round trip;
- smc-dbc realtime over the embedded (unix) bus, the raw-frame cycle: classic CAN and CAN FD at
  1 kHz; classic at 2 kHz; FD at 5 kHz (period 200 us) with ``bus.emulate_timing`` at 1/5 Mbit/s
  (the FD wire takes 110-128 us of it);
- ``hil`` start-up (command to the plant's first cycle) and the peak RSS (VmHWM) of each process;
- cia402 realtime over the embedded bus (SYNC from the master's own loop), one run;
- the highest rate at which smc-dbc classic over the embedded bus still holds (exit 0,
  converged, no more deadline misses than the floor + 0.1 % of the cycles), one run per rate.
``--before DIR`` also runs the 1 kHz classic row and the start-up/RSS row on the source tree DIR
(e.g. ``git archive BASE | tar -x -C DIR``: the code before a change), interleaved with the rest.
Each line: cycles, deadline misses, lateness p99, round trip p50/p99, controller cycle CPU p50,
the runs' exit statuses; then the targets of the issue, each against what was measured.

Run: .venv/bin/python benchmarks/bench_hil_realtime.py [--duration S] [--repeats N] [--quick]
     [--before DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_transport import wakeup_floor
from hil_children import children, status_mib

from bridge.config.hil_config import SCHEMA, load_hil_config
from bridge.config.run_config import RunConfig
from smc_hil import CONFIG_DIR, REPO_ROOT

REALTIME = CONFIG_DIR / "realtime.toml"
CIA402 = CONFIG_DIR / "cia402-sim.toml"
RATES_HZ = (1000, 2000, 3000, 4000, 5000)
#: The FD wire of the 5 kHz row: 1 Mbit/s arbitration, 5 Mbit/s data phase.
FD_WIRE = ["bus.fd=true", "bus.emulate_timing=true", "bus.data_bitrate=5000000"]
#: Rows of one sitting: name -> (config, --set values, rate [Hz]); each run --repeats times.
ROWS = {
    "smc-dbc classic": (REALTIME, [], 1000),
    "smc-dbc FD": (REALTIME, ["bus.fd=true"], 1000),
    "smc-dbc classic @ 2 kHz": (REALTIME, ["timing.rate_hz=2000"], 2000),
    "smc-dbc FD @ 5 kHz, wire 1/5 Mbit/s": (REALTIME, ["timing.rate_hz=5000", *FD_WIRE], 5000),
}
#: Deadline misses allowed beyond the floor's, as a fraction of the cycles: 1 kHz rows, faster.
MISS_ALLOWANCE, FAST_MISS_ALLOWANCE = 5e-4, 1e-3
#: /proc/PID/cmdline elements that name hil's children.
ROLES = {"plant": (b"plant",), "controller": (b"controller",)}
POLL_S = 0.2


def floor(duration_s: float, rate_hz: float) -> dict:
    """The bare pacing loop in a child process (so SCHED_FIFO applies to it alone)."""
    code = f"""
import json, sys
from bridge.core.cycle_engine import apply_settings
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
timing = RunConfig.of(load_hil_config({str(REALTIME)!r}, ["timing.rate_hz={rate_hz}"])).timing
apply_settings(timing.realtime_settings(), lambda *a, **k: None)
n = round({duration_s} * {rate_hz})
e = timing.cycle_engine(n)
e.start()
k = 0
while k < n:
    k += 1 + e.wait(k)
    e.slack()
e.stop()
print(json.dumps(e.stats()))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def hil(config: Path, duration_s: float, sets: list[str], source: Path | None = None,
        timeout_s: float | None = None) -> dict:
    """One `smc-hil hil` run (on the source tree ``source`` if given): its metrics.json (timing,
    outcome), the exit status, the start-up (command to the plant's first cycle) [s] and the
    peak RSS (VmHWM) of each child process [MiB]. A run still going after ``timeout_s`` [s] is
    stopped with SIGTERM (hil then stops its children and writes what it has)."""
    env = dict(os.environ)
    if source is not None:
        env["PYTHONPATH"] = str(source)
        # the older tree's own config: this tree's may carry keys the older code refuses
        config = source / Path(config).relative_to(REPO_ROOT)
    with tempfile.TemporaryDirectory() as out:
        args = [a for s in sets for a in ("--set", s)]
        started = time.time()
        # stderr into a file, not a pipe: a pipe nobody reads until the end blocks a run that
        # writes more than its buffer (a slow guest's warnings)
        with open(Path(out) / "hil.stderr", "w+") as err:
            proc = subprocess.Popen([sys.executable, "-m", "smc_hil.cli", "hil", "--config",
                                     str(config), "--duration", str(duration_s), "--out", out, *args],
                                    stdout=subprocess.DEVNULL, stderr=err, text=True,
                                    cwd=source or None, env=env)
            peaks = _watch_rss(proc, timeout_s)
            proc.wait()
            err.seek(0)
            stderr = err.read()
        path = Path(out) / "metrics.json"
        if not path.is_file():
            return {"error": stderr.strip().splitlines()[-1:], "exit": proc.returncode}
        m = json.loads(path.read_text())
        return {**m["timing"], "outcome": m.get("outcome", {}), "exit": proc.returncode,
                "startup_s": _first_cycle(Path(out)) - started, "rss_mib": peaks}


def _watch_rss(proc: subprocess.Popen, timeout_s: float | None = None) -> dict[str, float]:
    """Peak RSS (VmHWM) [MiB] of ``proc``'s plant and controller children, polled until it ends
    (SIGTERM once after ``timeout_s`` [s])."""
    pids: dict[str, int] = {}
    peaks: dict[str, float] = {}
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while proc.poll() is None:
        if deadline is not None and time.monotonic() > deadline:
            proc.terminate()
            deadline = None
        if len(pids) < len(ROLES):
            pids = _children(proc.pid)
        for role, pid in pids.items():
            hwm = _vm_hwm_mib(pid)
            if hwm is not None:
                peaks[role] = max(peaks.get(role, 0.0), hwm)
        time.sleep(POLL_S)
    return peaks


def _children(pid: int) -> dict[str, int]:
    return children(pid, ROLES)


def _vm_hwm_mib(pid: int) -> float | None:
    return status_mib(pid, "VmHWM")
    return None


def _first_cycle(out: Path) -> float:
    """Wall time [s, epoch] the plant entered RUNNING (its cycle 0 follows); NaN without a
    plant of this protocol (cia402: simulated drives)."""
    events = out / "plant_events.jsonl"
    if not events.is_file():
        return float("nan")
    for text in events.read_text().splitlines():
        event = json.loads(text)
        if event.get("event") == "state" and event.get("new") == "RUNNING":
            return event["t_wall"]
    return float("nan")


def median_run(runs: list[dict]) -> dict:
    """One row of the medians of ``runs`` (the failed ones listed apart); exit statuses and
    outcomes of all of them."""
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return runs[0]
    med = lambda values: statistics.median(values) if values else None  # noqa: E731
    row = dict(ok[len(ok) // 2])
    for key in ("round_trip_us", "controller_cycle_cpu_us", "lateness_us"):
        row[key] = {q: med([r[key][q] for r in ok if r.get(key)]) for q in ("p50_us", "p99_us")}
    sides = ok[0].get("deadline_misses_by_side") or {}
    row["deadline_misses_by_side"] = {s: med([r["deadline_misses_by_side"][s] for r in ok])
                                      for s in sides}
    row["cycles_by_side"] = {s: med([r["cycles_by_side"][s] for r in ok]) for s in sides}
    row["cycles"] = med([r["cycles"] for r in ok])
    row["startup_s"] = med([r["startup_s"] for r in ok])
    roles = {k for r in ok for k in r.get("rss_mib", {})}
    row["rss_mib"] = {k: med([r["rss_mib"][k] for r in ok if k in r.get("rss_mib", {})])
                      for k in sorted(roles)}
    row["exits"] = [r["exit"] for r in runs]
    row["exit"] = max(r["exit"] for r in runs)
    row["converged_all"] = len(ok) == len(runs) and all(
        r["outcome"].get("converged") for r in ok)
    return row


def _p(d: dict | None, key: str) -> float | None:
    return None if not d else d.get(key)


def line(name: str, t: dict) -> str:
    if "error" in t:
        return f"{name}: failed (exit {t['exit']}): {t['error']}"
    sync = t.get("cia402_sync") or {}
    lat = sync.get("sync_lateness_us") if sync else t.get("lateness_us")
    fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    return (f"{name}: cycles {t.get('cycles')}, deadline misses {t.get('deadline_misses_by_side')}, "
            f"{'SYNC ' if sync else ''}lateness p99 {fmt(_p(lat, 'p99_us'))} us, round trip p50/p99 "
            f"{fmt(_p(t.get('round_trip_us'), 'p50_us'))}/{fmt(_p(t.get('round_trip_us'), 'p99_us'))} us, "
            f"controller cycle CPU p50 {fmt(_p(t.get('controller_cycle_cpu_us'), 'p50_us'))} us, "
            f"outcome {t['outcome'].get('status')} (exit {t.get('exits', t['exit'])})")


def startup_line(name: str, t: dict) -> str:
    if "error" in t:
        return f"{name}: failed (exit {t['exit']})"
    rss = ", ".join(f"{k} {v:.0f} MiB" for k, v in t["rss_mib"].items())
    return f"{name}: hil start-up (command to first cycle) {t['startup_s']:.2f} s; peak RSS {rss}"


def holds(t: dict, floor_misses_fraction: float, allowance: float = FAST_MISS_ALLOWANCE) -> bool:
    """Held: exit 0, converged, deadline misses within the floor + ``allowance`` of the cycles,
    on every side."""
    if "error" in t or not t.get("cycles_by_side") or t.get("exit") != 0:
        return False
    if not t.get("converged_all", t.get("outcome", {}).get("converged", False)):
        return False
    return all(t["deadline_misses_by_side"][s] <= (floor_misses_fraction + allowance) * n
               for s, n in t["cycles_by_side"].items())


def has_key(key: str) -> bool:
    table, _, name = key.partition(".")
    return name in SCHEMA.get(table, {})


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs per row")
    parser.add_argument("--quick", action="store_true", help="2 s runs, 1 repeat, rates to 3 kHz")
    parser.add_argument("--before", type=Path, help="source tree of the code before a change")
    args = parser.parse_args()
    duration = 2.0 if args.quick else args.duration
    repeats = 1 if args.quick else args.repeats
    started = time.monotonic()
    rows = dict(ROWS)
    if args.before is not None:
        rows["before: smc-dbc classic"] = (REALTIME, [], 1000)
    rates = sorted({rate for _c, _s, rate in rows.values()})
    floors: dict[int, list[dict]] = {rate: [] for rate in rates}
    runs: dict[str, list[dict]] = {name: [] for name in rows}
    loads, wakeups = [], []
    for _ in range(repeats):  # interleaved: each repeat runs every row once
        for rate in rates:
            floors[rate].append(floor(duration, rate))
        wakeups.append(wakeup_floor(round(duration * 1000), 1000.0, "select", _priority()))
        for name, (config, sets, _rate) in rows.items():
            source = args.before if name.startswith("before:") else None
            runs[name].append(hil(config, duration, sets, source))
            loads.append(os.getloadavg()[0])
    f = {rate: _median_floor(fs) for rate, fs in floors.items()}
    for rate, fl in f.items():
        print(f"floor (bare pacing loop, realtime.toml settings, {rate} Hz, median of {repeats}): "
              f"misses {fl['deadline_misses']} of {round(duration * rate)}, lateness p50/p99 "
              f"{fl['lateness']['p50_us']:.1f}/{fl['lateness']['p99_us']:.1f} us")
    wake = {k: statistics.median(w[k] for w in wakeups)
            for k in ("echo_cpu_p50_us", "rtt_p50_us", "rtt_p99_us")}
    print(f"wake-up floor (select + recv + send, SCHED_FIFO, 1 kHz, median of {repeats}): thread "
          f"CPU of the woken side p50 {wake['echo_cpu_p50_us']:.1f} us, round trip p50/p99 "
          f"{wake['rtt_p50_us']:.0f}/{wake['rtt_p99_us']:.0f} us")
    results = {name: median_run(rs) for name, rs in runs.items()}
    for name, (_config, _sets, rate) in rows.items():
        t = results[name]
        ok = holds(t, f[rate]["deadline_misses"] / round(duration * rate),
                   MISS_ALLOWANCE if rate == 1000 else FAST_MISS_ALLOWANCE)
        print(line(name, t) + f" -> {'holds' if ok else 'does not hold'}", flush=True)
    for name in ("smc-dbc classic", "before: smc-dbc classic"):
        if name in results:
            print(startup_line(name, results[name]))
    print(f"load average (1 min) during the rows: min {min(loads):.1f}, median "
          f"{statistics.median(loads):.1f}, max {max(loads):.1f} (2 cores)")
    results["cia402 (loop SYNC)"] = hil(CIA402, duration, ["timing.mode=realtime"])
    print(line("cia402 (loop SYNC)", results["cia402 (loop SYNC)"]), flush=True)
    print(f"highest rate that holds (smc-dbc classic, embedded): {_ladder(args, duration)} Hz")
    print(f"load average now {os.getloadavg()[0]:.1f}")
    missed = _targets(f[1000], results, wake["echo_cpu_p50_us"])
    print(f"benchmark wall time {time.monotonic() - started:.0f} s")
    return 1 if missed else 0  # a MISSED target is a failed benchmark (make bench exits 1)


def _median_floor(runs: list[dict]) -> dict:
    return {"deadline_misses": statistics.median(r["deadline_misses"] for r in runs),
            "lateness": {q: statistics.median(r["lateness"][q] for r in runs)
                         for q in ("p50_us", "p99_us", "max_us")}}


def _ladder(args, duration: float) -> int | None:
    """The highest rate of RATES_HZ at which smc-dbc classic holds (one run each, in order)."""
    highest = None
    for rate in RATES_HZ[:3] if args.quick else RATES_HZ:
        run_s = min(duration, 5.0)
        fl = floor(run_s, rate)
        t = hil(REALTIME, run_s, [f"timing.rate_hz={rate}"])
        ok = holds(t, fl["deadline_misses"] / round(run_s * rate))
        print(line(f"smc-dbc classic @ {rate} Hz", t) + f" -> {'holds' if ok else 'does not hold'}"
              f" (floor misses {fl['deadline_misses']})", flush=True)
        if not ok:
            break
        highest = rate
    return highest


def _priority() -> int:
    """realtime.toml's SCHED_FIFO priority (the wake-up floor runs at it)."""
    return RunConfig.of(load_hil_config(str(REALTIME), [])).timing.realtime_priority


def _targets(f: dict, results: dict, wake_cpu_us: float | None = None) -> int:
    """The issue's targets against what this run measured; returns how many were MISSED
    (a run that could not measure them counts as one). ``wake_cpu_us``: the wake-up floor's
    thread CPU per cycle [us], printed beside the controller's."""
    c = results.get("smc-dbc classic", {})
    if "error" in c:
        print(f"targets: not measured ({c['error']}) MISSED")
        return 1
    lat, rt = c.get("lateness_us") or {}, c.get("round_trip_us") or {}
    comp = c.get("controller_cycle_cpu_us") or {}
    n = c.get("cycles") or 1
    misses = sum((c.get("deadline_misses_by_side") or {}).values())
    cia = (results.get("cia402 (loop SYNC)", {}).get("cia402_sync") or {})
    checks = [
        ("misses <= floor + 0.05 % of cycles", misses, f["deadline_misses"] + 5e-4 * n),
        ("lateness p99 <= floor p99 + 50 us", lat.get("p99_us"), f["lateness"]["p99_us"] + 50),
        ("embedded round trip p50 <= 150 us", rt.get("p50_us"), 150),
        ("embedded round trip p99 <= 400 us", rt.get("p99_us"), 400),
        ("controller cycle CPU p50 <= 40 us", comp.get("p50_us"), 40),
        ("smc-dbc 1 kHz exit status 0", c.get("exit"), 0),
        ("CiA 402 SYNC lateness p99 <= 100 us", _p(cia.get("sync_lateness_us"), "p99_us"), 100),
    ]
    missed = 0
    for text, value, limit in checks:
        verdict = "n/a" if value is None else ("met" if value <= limit else "MISSED")
        missed += verdict == "MISSED"
        shown = "-" if value is None else f"{value:.1f}"
        print(f"target {text}: measured {shown} (limit {limit:.1f}) {verdict}")
    if wake_cpu_us and comp.get("p50_us"):
        print(f"controller cycle CPU p50 {comp['p50_us']:.0f} us = {comp['p50_us'] / wake_cpu_us:.1f}"
              f" x the wake-up floor's {wake_cpu_us:.1f} us (same sitting)")
    return missed


if __name__ == "__main__":
    sys.exit(main())
