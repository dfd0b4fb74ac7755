"""Soak (issue 13, not in CI): one realtime HIL run of N minutes at 1 kHz (default 30).

Reports deadline misses per hour (each side), the worst wake-up lateness, the resident memory
(VmRSS) of the plant, the controller and the bus's own process, where it has one (the hub,
python-can-remote's server or the unix bus's wire node; the default unix bus has none: "no such
process"), over time, and the trace's size per hour. Memory is sampled from /proc/PID/status
every ``--sample-s`` seconds. The bound: after
the warm-up (the first ``--warmup-s`` seconds: imports, FMU load, first allocations) a process's
RSS grows by at most ``--rss-bound-mb-per-hour`` (least-squares slope of its samples). Default
35 MB/h: the plant's cycle engine keeps every cycle's wake-up lateness (8 B per cycle, 28.8 MB
per hour at 1 kHz, preallocated for the run and touched as it goes) and nothing else may grow
by more than 6 MB/h. The samples are kept in DIR/soak_rss.csv.

Run: .venv/bin/python benchmarks/bench_soak.py [--minutes 30] [--out DIR]
     .venv/bin/python benchmarks/bench_soak.py --minutes 5 --set timing.rate_hz=1000
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from hil_children import children, status_mib

from smc_hil import CONFIG_DIR

REALTIME = CONFIG_DIR / "realtime.toml"
#: Processes sampled: role -> the argv elements that mark it among hil's children.
ROLES = {"plant": (b"plant",), "controller": (b"controller",),
         "bus server": (b"bridge.can.can_hub", b"can_remote", b"bridge.can.unix_wire")}
#: The roles every run has (the bus server only some buses).
SIDES = ("plant", "controller")


def rss_mb(pid: int) -> float | None:
    """VmRSS of ``pid`` [MB], None once it is gone."""
    return status_mib(pid, "VmRSS")
    return None


def soak(minutes: float, out: Path, sample_s: float, sets: list[str]) -> list[dict]:
    """Run hil; sample RSS and the trace size while it runs; returns the samples."""
    cmd = [sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(REALTIME),
           "--duration", str(minutes * 60), "--out", str(out),
           *[a for s in sets for a in ("--set", s)]]
    hil = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples, pids, t0 = [], {}, time.monotonic()
    try:
        while hil.poll() is None:
            time.sleep(sample_s)
            pids = pids if all(side in pids for side in SIDES) else children(hil.pid, ROLES)
            trace = out / "trace.blf"
            row = {"t_s": round(time.monotonic() - t0, 1),
                   "trace_bytes": trace.stat().st_size if trace.is_file() else 0}
            row.update({role: rss_mb(pid) for role, pid in pids.items()})
            if "plant" in pids and row.get("plant") is None:
                break  # the loop is over; hil is collecting
            samples.append(row)
            print(f"  {row}", file=sys.stderr, flush=True)
        hil.wait()
    finally:
        if hil.poll() is None:
            hil.terminate()
            hil.wait()
    with (out / "soak_rss.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, ["t_s", "trace_bytes", *ROLES])
        writer.writeheader()
        writer.writerows(samples)
    return samples


def report(out: Path, samples: list[dict], warmup_s: float, bound_mb: float) -> list[str]:
    m = json.loads((out / "metrics.json").read_text())
    t = m["timing"]
    hours = t["cycles"] / t["rate_hz"] / 3600
    lines = [f"{t['cycles']} cycles at {t['rate_hz']:.0f} Hz ({hours * 60:.1f} min), outcome "
             f"{m['outcome']['status']}"]
    for side, misses in (t.get("deadline_misses_by_side") or {}).items():
        lines.append(f"  {side}: {misses} deadline misses = {misses / hours:.0f} per hour")
    acc = t.get("plant_cycle_accounting") or {}
    lines.append(f"  worst lateness {t['lateness_us']['max_us']:.0f} us (p99 "
                 f"{t['lateness_us']['p99_us']:.1f} us); late {acc.get('late')}, skipped "
                 f"{acc.get('skipped')}; round trip p99 {t['round_trip_us']['p99_us']:.0f} us")
    size = (out / "trace.blf").stat().st_size
    lines.append(f"  trace.blf {size / 1e6:.1f} MB = {size / 1e6 / hours:.0f} MB per hour")
    after = [s for s in samples if s["t_s"] >= warmup_s] or samples
    for role in ROLES:
        values = [s[role] for s in after if s.get(role) is not None]
        if not values:
            lines.append(f"  {role}: no RSS samples" if role in SIDES
                         else f"  {role}: no such process (this bus has no server)")
            continue
        times = [s["t_s"] for s in after if s.get(role) is not None]
        per_hour = float(np.polyfit(times, values, 1)[0]) * 3600 if len(values) > 1 else 0.0
        verdict = "within" if per_hour <= bound_mb else "BEYOND"
        lines.append(f"  {role} RSS {values[0]:.1f} -> {values[-1]:.1f} MB after the warm-up "
                     f"(max {max(values):.1f}): {per_hour:+.1f} MB per hour, {verdict} the bound "
                     f"{bound_mb:g} MB per hour")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--sample-s", type=float, default=5.0, help="RSS sample period [s]")
    parser.add_argument("--warmup-s", type=float, default=60.0, help="growth counted after [s]")
    parser.add_argument("--rss-bound-mb-per-hour", type=float, default=35.0,
                        help="allowed RSS growth of each process after the warm-up [MB/h]")
    parser.add_argument("--out", type=Path, help="run folder (default: a temporary one)")
    parser.add_argument("--set", action="append", default=[], help="passed to hil")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="smc_soak_"))
    samples = soak(args.minutes, out, args.sample_s, args.set)
    print("\n".join([f"soak: {out}", *report(out, samples, args.warmup_s, args.rss_bound_mb_per_hour)]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
