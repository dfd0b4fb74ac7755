"""CiA 402 master at 1 kHz against its floor, in one sitting (issue 21 item 5; a benchmark, not
a test).

Rows, each run ``--repeats`` (default 3) times interleaved, ``--duration`` s (default 10) each,
medians printed beside the floor of the same sitting and the load average:
- the floor: the bare pacing loop of :class:`bridge.core.cycle_engine.CycleEngine` with the
  settings of hil_configs/realtime.toml, doing nothing in its cycles (bench_hil_realtime's);
- ``smc-hil hil`` with hil_configs/cia402-sim.toml in realtime: two simulated drives and the
  force sensor, SYNC from the master's own loop, on the embedded hub (as the config says) and
  on the unix bus (``bus.embedded_server = "unix"``, the default embedded transport);
- the unix-bus row with ``cia402.tpdo_read = "before_sync"`` (the master wakes once a cycle);
- with ``--tree LABEL=DIR`` (repeatable) the same rows on the source tree DIR (e.g. ``git
  archive BASE | tar -x -C DIR``: the code before a change), interleaved with this tree's.
Each line: SYNC deadlines, misses (late + skipped), SYNC lateness p99, round trip (SYNC to the
last TPDO) p50/p99, master cycle CPU p50 (SYNC to RPDOs sent, the pacing spin excluded; absent
in a tree without it), the pacing's CPU p50, the controller's cycle CPU p50 (spin included),
the simulated drives' loop CPU per SYNC p50 and their process's CPU per SYNC (every thread;
absent in a tree without them), the misses split into late and skipped SYNCs, the TPDOs
missing and late, the misses by cause (controller_stats.json ``cia402.miss_causes``: the
TPDO wait ran past the deadline, the master's own work did, or it woke late), exit statuses.
Then the targets of item 5 on this tree's unix-bus row: SYNC lateness p99 <= 100 us, misses <=
floor + 0.1 % of the SYNC deadlines, master cycle CPU p50 <= 100 us, exit 0.

Run: .venv/bin/python benchmarks/bench_cia402_realtime.py [--duration S] [--repeats N]
     [--tree LABEL=DIR ...]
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

from bench_hil_realtime import floor

from smc_hil import CONFIG_DIR, REPO_ROOT

#: Rows: name -> --set values on hil_configs/cia402-sim.toml.
ROWS = {"cia402 hub": ["timing.mode=realtime"],
        "cia402 unix bus": ["timing.mode=realtime", "bus.embedded_server=unix", "bus.channel="],
        # the TPDOs read in the pacing of the next SYNC: one wake-up a cycle (a tree without
        # cia402.tpdo_read refuses the key: its row reports the error and exit 2)
        "cia402 unix bus, TPDOs read before SYNC": ["timing.mode=realtime", "bus.embedded_server=unix",
                                                    "bus.channel=", "cia402.tpdo_read=before_sync"]}
#: The row the targets are judged on.
TARGET_ROW = "cia402 unix bus"
#: Deadline misses allowed beyond the floor's, as a fraction of the SYNC deadlines.
MISS_ALLOWANCE = 1e-3


def hil(tree: Path, duration_s: float, sets: list[str]) -> dict:
    """One realtime ``hil`` run of the cia402-sim config on source tree ``tree``: the master's
    SYNC figures (metrics.json ``timing.cia402_sync``) and the exit status."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    with tempfile.TemporaryDirectory() as out:
        args = [a for s in sets for a in ("--set", s)]
        proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config",
                               str(tree / CONFIG_DIR.relative_to(REPO_ROOT) / "cia402-sim.toml"),
                               "--duration", str(duration_s), "--out", out, *args],
                              capture_output=True, text=True, env=env, cwd=tree)
        path = Path(out) / "metrics.json"
        if not path.is_file():
            return {"error": proc.stderr.strip().splitlines()[-1:], "exit": proc.returncode}
        timing = json.loads(path.read_text())["timing"]
    sync = timing.get("cia402_sync") or {}
    cell = timing.get("cia402_cell") or {}
    p = lambda key, q="p50_us": (sync.get(key) or {}).get(q)  # noqa: E731
    return {"exit": proc.returncode, "deadlines": (timing.get("cycles_by_side") or {}).get("controller"),
            "misses": sync.get("deadline_misses"), "sync_late": sync.get("sync_late"),
            "skipped": sync.get("skipped_cycles"), "missing_tpdos": sync.get("missing_tpdos"),
            "late_tpdos": sync.get("late_tpdos"),
            **{f"miss {cause}": n for cause, n in (sync.get("miss_causes") or {}).items()},
            "cell_cpu_p50_us": (cell.get("cell_cycle_cpu_us") or {}).get("p50_us"),
            "cell_process_cpu_us": cell.get("process_cpu_per_sync_us"),
            "lateness_p99_us": p("sync_lateness_us", "p99_us"),
            "round_trip_p50_us": p("round_trip_us"), "round_trip_p99_us": p("round_trip_us", "p99_us"),
            "master_cpu_p50_us": p("master_cycle_cpu_us"), "pacing_cpu_p50_us": p("sync_pacing_cpu_us"),
            "controller_cpu_p50_us": (timing.get("controller_cycle_cpu_us") or {}).get("p50_us")}


def medians(runs: list[dict]) -> dict:
    """Per figure the median of the runs that have it; exit statuses as a list."""
    keys = [k for k in runs[0] if k not in ("exit", "error")]
    out = {k: statistics.median(v) if (v := [r[k] for r in runs if r.get(k) is not None]) else None
           for k in keys}
    return {**out, "exits": [r["exit"] for r in runs]}


def line(name: str, m: dict) -> str:
    fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    return (f"{name}: SYNC deadlines {fmt(m.get('deadlines'))}, misses {fmt(m.get('misses'))}, "
            f"SYNC lateness p99 {fmt(m.get('lateness_p99_us'))} us, round trip p50/p99 "
            f"{fmt(m.get('round_trip_p50_us'))}/{fmt(m.get('round_trip_p99_us'))} us, master cycle "
            f"CPU p50 {fmt(m.get('master_cpu_p50_us'))} us (pacing {fmt(m.get('pacing_cpu_p50_us'))} "
            f"us apart), controller cycle CPU p50 {fmt(m.get('controller_cpu_p50_us'))} us, drives' "
            f"cell loop CPU p50 {fmt(m.get('cell_cpu_p50_us'))} us per SYNC (its process "
            f"{fmt(m.get('cell_process_cpu_us'))} us), misses late/skipped {fmt(m.get('sync_late'))}/"
            f"{fmt(m.get('skipped'))}, TPDOs missing/late {fmt(m.get('missing_tpdos'))}/"
            f"{fmt(m.get('late_tpdos'))}, misses by cause "
            f"{', '.join(f'{k[5:]} {fmt(v)}' for k, v in m.items() if k.startswith('miss ')) or '-'}, "
            f"exits {m['exits']}")


def targets(floor_fraction: float, m: dict) -> int:
    """Item 5's targets against the medians ``m`` of the target row; returns how many were
    MISSED (a figure that could not be measured counts as missed)."""
    deadlines = m.get("deadlines") or 0
    checks = [("SYNC lateness p99 <= 100 us", m.get("lateness_p99_us"), 100.0),
              ("misses <= floor + 0.1 % of SYNC deadlines", m.get("misses"),
               (floor_fraction + MISS_ALLOWANCE) * deadlines),
              ("master cycle CPU p50 <= 100 us", m.get("master_cpu_p50_us"), 100.0),
              ("every run exit 0", max(m["exits"]) if m["exits"] else None, 0)]
    missed = 0
    for text, value, limit in checks:
        verdict = "MISSED" if value is None or value > limit else "met"
        missed += verdict == "MISSED"
        shown = "-" if value is None else f"{value:.1f}"
        print(f"target CiA 402 {text}: measured {shown} (limit {limit:.1f}) {verdict}")
    return missed


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs per row")
    parser.add_argument("--tree", action="append", default=[], metavar="LABEL=DIR",
                        help="also run the rows on this source tree")
    args = parser.parse_args()
    trees = {"this": REPO_ROOT, **{t.split("=", 1)[0]: Path(t.split("=", 1)[1]) for t in args.tree}}
    started = time.monotonic()
    floors, runs = [], {(t, r): [] for t in trees for r in ROWS}
    for i in range(args.repeats):
        f = floor(args.duration, 1000.0)
        floors.append(f["deadline_misses"] / max(1, f["on_time"] + f["late"] + f["skipped"]))
        print(f"round {i + 1}: floor misses {f['deadline_misses']}, lateness p99 "
              f"{f['lateness']['p99_us']:.1f} us", flush=True)
        for (tree, row), done in runs.items():
            done.append(hil(trees[tree], args.duration, ROWS[row]))
        print(f"round {i + 1}: load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    floor_fraction = statistics.median(floors)
    print(f"floor (bare pacing loop, realtime.toml settings, 1 kHz): misses median "
          f"{100 * floor_fraction:.3f} % of the cycles")
    results = {key: medians(done) for key, done in runs.items()}
    for (tree, row), m in results.items():
        print(line(f"{row} [{tree}]", m))
    missed = targets(floor_fraction, results["this", TARGET_ROW])
    print(f"benchmark wall time {time.monotonic() - started:.0f} s")
    return 1 if missed else 0  # a MISSED target is a failed benchmark (make bench exits 1)


if __name__ == "__main__":
    sys.exit(main())
