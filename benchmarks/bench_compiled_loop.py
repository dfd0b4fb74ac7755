"""The compiled closed loop against the bare C plant loop and the Python loop, one run each.

  bare-c     the plant alone in C on the run's grid (fmu_src/c/bench/plant_replay.c: doStep and
             modelOutputs as fmu_src/c/bench/driver.c, the scenario's parameters, the closed
             loop's commands replayed), timed inside the C program;
  compiled   bridge.sim.compiled_loop.CompiledLoop.run(): plant and SmcController law in C, one
             ctypes call, series into numpy (set-up of the call included);
  compiled+bar  the same with its progress bar (``run(progress=True)``: the C call in a thread,
             the bar reading the rows written every 0.1 s), what ``simulate --engine compiled``
             does (the bar itself is drawn on stderr once the run has taken a second);
  python     bridge.sim.simulate.ClosedLoop.run(): FMPy-loaded FMU and the Python controller.
Prints microseconds per control step (best of ``--repeat``), the ratio compiled / bare-c
(aim <= 1.5), python / compiled and the bar's cost, and checks that the loops gave the same
series.

Run: .venv/bin/python benchmarks/bench_compiled_loop.py [--scenario NAME] [--rate HZ] [--repeat N]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bridge.config.scenario import load_scenario  # noqa: E402
from bridge.sim.compiled_loop import CompiledLoop  # noqa: E402
from bridge.sim.simulate import ClosedLoop  # noqa: E402
from fmu_src import build  # noqa: E402
from fmu_src.variables import MODELS  # noqa: E402


def bare_c(scenario, series: dict, tmp: Path) -> float:
    """Seconds per step of the plant alone, replaying the run's commands (module text)."""
    model = MODELS[scenario.model]
    vr = model.by_name()
    src = build._stage(scenario.model, "2.0", tmp / "fmu")
    exe = tmp / "plant_replay"
    files = [model.c_source, *build.COMMON_SOURCES]
    subprocess.run(["gcc", "-O2", "-std=c99", f"-I{src}", str(build.C_DIR / "bench" / "plant_replay.c"),
                    *[str(src / f) for f in files], "-o", str(exe), "-lm"], check=True)
    commands = ("u1", "u2") if "u1" in series else ("u",)
    params = scenario.fmu_params()
    u = np.column_stack([series[c][:-1] for c in commands])
    dt = float(series["time"][1] - series["time"][0])
    head = [len(params), len(commands), len(u), dt]
    pairs = [x for n, v in params.items() for x in (vr[n].vr, v)]
    blob = np.concatenate([head, pairs, [vr[c].vr for c in commands], u.ravel()]).astype(np.float64)
    data = tmp / "replay.bin"
    blob.tofile(data)
    out = subprocess.run([str(exe), str(data)], capture_output=True, text=True, check=True)
    return float(out.stdout.split()[0]) * 1e-9


def timed(loop, progress: bool = False) -> tuple[float, dict]:
    t0 = time.perf_counter()
    loop.run(progress)
    return time.perf_counter() - t0, loop.valid_series()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="cartesian")
    ap.add_argument("--rate", type=float, help="control rate [Hz] (default: the scenario's)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    sets = [f"scenario.rate_hz={args.rate}"] if args.rate else []
    sc = load_scenario(args.scenario, sets)
    CompiledLoop(sc).run()                       # build and load the library outside the clock
    best = {"bare-c": np.inf, "compiled": np.inf, "compiled+bar": np.inf, "python": np.inf}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            wall, series = timed(CompiledLoop(sc))
            steps = len(series["time"]) - 1
            best["compiled"] = min(best["compiled"], wall / steps)
            bar_wall, bar_series = timed(CompiledLoop(sc), progress=True)
            best["compiled+bar"] = min(best["compiled+bar"], bar_wall / steps)
            py_wall, py_series = timed(ClosedLoop(sc))
            best["python"] = min(best["python"], py_wall / steps)
            if any(not np.array_equal(series[k], other[k]) for k in series
                   for other in (py_series, bar_series)):
                print("the two loops differ", file=sys.stderr)
                return 1
            best["bare-c"] = min(best["bare-c"], bare_c(sc, series, Path(tmp) / str(i)))
    load = os.getloadavg()[0]
    print(f"{args.scenario}: {steps} control steps at {sc.run['rate_hz']:g} Hz, best of "
          f"{args.repeat}, load average {load:.1f} (2 cores)")
    print(f"{'loop':10s} {'us/step':>8s}")
    for name, per in best.items():
        print(f"{name:10s} {1e6 * per:8.3f}")
    print(f"ratio compiled / bare-c = {best['compiled'] / best['bare-c']:.2f} (aim <= 1.5)   "
          f"python / compiled = {best['python'] / best['compiled']:.1f}   series equal: yes")
    print(f"progress bar: compiled+bar / compiled = {best['compiled+bar'] / best['compiled']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
