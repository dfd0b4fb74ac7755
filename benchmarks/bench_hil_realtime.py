"""Realtime HIL against its floor, in one run (issue 9's benchmark; not a test).

Measured, each ``--duration`` s (default 10) at 1 kHz unless said:
- the floor: the bare pacing loop of :class:`bridge.core.cycle_engine.CycleEngine` with the settings
  of hil_configs/realtime.toml (same spin, SCHED_FIFO priority), doing nothing in its cycles;
- smc-dbc realtime over the embedded bus: classic CAN; CAN FD; with ``bus.emulate_timing`` at
  1 Mbit/s classic and 1/5 Mbit/s FD (where the hub has it);
- cia402 realtime over the embedded bus (SYNC from the master's own loop);
- the highest rate at which smc-dbc over the embedded bus still holds (no more deadline misses
  than the floor + 0.05 % of the cycles, and the run's outcome not "missed deadlines").
Each line: cycles, deadline misses, lateness p99, round trip p50/p99, controller compute p50,
the run's outcome; then the targets of the issue, each against what was measured.

Run: .venv/bin/python benchmarks/bench_hil_realtime.py [--duration S] [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from smc_hil import CONFIG_DIR

REALTIME = CONFIG_DIR / "realtime.toml"
CIA402 = CONFIG_DIR / "cia402-sim.toml"
RATES_HZ = (1000, 2000, 3000, 4000, 5000)


def floor(duration_s: float, rate_hz: float) -> dict:
    """The bare pacing loop in a child process (so SCHED_FIFO applies to it alone)."""
    code = f"""
import json, sys
from bridge.core.cycle_engine import CycleEngine, RealtimeSettings, apply_settings
from bridge.config.hil_config import load_hil_config
cfg = load_hil_config({str(REALTIME)!r}, ["timing.rate_hz={rate_hz}"])
apply_settings(RealtimeSettings.from_timing(cfg["timing"]), lambda *a, **k: None)
n = round({duration_s} * {rate_hz})
e = CycleEngine.from_config(cfg, n)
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


def hil(config: Path, duration_s: float, sets: list[str]) -> dict:
    """One `smc-hil hil` run; its metrics.json (timing, outcome) and the exit status."""
    with tempfile.TemporaryDirectory() as out:
        args = [a for s in sets for a in ("--set", s)]
        proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(config),
                               "--duration", str(duration_s), "--out", out, *args],
                              capture_output=True, text=True)
        path = Path(out) / "metrics.json"
        if not path.is_file():
            return {"error": proc.stderr.strip().splitlines()[-1:], "exit": proc.returncode}
        m = json.loads(path.read_text())
        return {**m["timing"], "outcome": m.get("outcome", {}), "exit": proc.returncode}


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
            f"outcome {t['outcome'].get('status')} (exit {t['exit']})")


def holds(t: dict, floor_misses_fraction: float) -> bool:
    """Deadlines held: misses within the floor + 0.05 % of the cycles, on every side."""
    if "error" in t or not t.get("cycles_by_side"):
        return False
    return all(t["deadline_misses_by_side"][s] <= (floor_misses_fraction + 5e-4) * n
               for s, n in t["cycles_by_side"].items())


def has_key(key: str) -> bool:
    from bridge.config.hil_config import SCHEMA
    table, _, name = key.partition(".")
    return name in SCHEMA.get(table, {})


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    parser.add_argument("--quick", action="store_true", help="2 s runs, rates up to 3 kHz")
    args = parser.parse_args()
    duration = 2.0 if args.quick else args.duration
    started = time.monotonic()
    f = floor(duration, 1000.0)
    n_floor = round(duration * 1000)
    floor_frac = f["deadline_misses"] / n_floor
    print(f"floor (bare pacing loop, realtime.toml settings, 1 kHz): misses {f['deadline_misses']} "
          f"of {n_floor}, late {f['late']}, skipped {f['skipped']}, lateness p50/p99/max "
          f"{f['lateness']['p50_us']:.1f}/{f['lateness']['p99_us']:.1f}/{f['lateness']['max_us']:.0f} us")
    runs = {"smc-dbc classic": (REALTIME, []), "smc-dbc FD": (REALTIME, ["bus.fd=true"])}
    if has_key("bus.emulate_timing"):
        runs["smc-dbc classic, wire 1 Mbit/s"] = (REALTIME, ["bus.emulate_timing=true"])
        runs["smc-dbc FD, wire 1/5 Mbit/s"] = (REALTIME, ["bus.emulate_timing=true", "bus.fd=true",
                                                          "bus.data_bitrate=5000000"])
    else:
        print("bus.emulate_timing: not in this build's config schema (skipped)")
    runs["cia402 (loop SYNC)"] = (CIA402, ["timing.mode=realtime"])
    results = {}
    for name, (config, sets) in runs.items():
        results[name] = hil(config, duration, sets)
        print(line(name, results[name]), flush=True)
    highest = None
    for rate in RATES_HZ[:3] if args.quick else RATES_HZ:
        t = hil(REALTIME, min(duration, 5.0), [f"timing.rate_hz={rate}"])
        ok = holds(t, floor_frac)
        print(line(f"smc-dbc classic @ {rate} Hz", t) + f" -> {'holds' if ok else 'does not hold'}",
              flush=True)
        if not ok:
            break
        highest = rate
    print(f"highest rate that holds (smc-dbc classic, embedded): {highest} Hz")
    missed = _targets(f, results)
    print(f"benchmark wall time {time.monotonic() - started:.0f} s")
    return 1 if missed else 0  # a MISSED target is a failed benchmark (make bench exits 1)


def _targets(f: dict, results: dict) -> int:
    """The issue's targets against what this run measured; returns how many were MISSED
    (a run that could not measure them counts as one)."""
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
        ("embedded round trip p50 <= 250 us", rt.get("p50_us"), 250),
        ("embedded round trip p99 <= 600 us", rt.get("p99_us"), 600),
        ("controller cycle CPU p50 <= 40 us", comp.get("p50_us"), 40),
        ("CiA 402 SYNC lateness p99 <= 100 us", _p(cia.get("sync_lateness_us"), "p99_us"), 100),
    ]
    missed = 0
    for text, value, limit in checks:
        verdict = "n/a" if value is None else ("met" if value <= limit else "MISSED")
        missed += verdict == "MISSED"
        shown = "-" if value is None else f"{value:.1f}"
        print(f"target {text}: measured {shown} (limit {limit:.1f}) {verdict}")
    return missed


if __name__ == "__main__":
    sys.exit(main())
