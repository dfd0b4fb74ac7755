"""In-process closed-loop speed: ``cartesian`` at 10 kHz over 5 s (50 000 control steps).

Measured in one run, best of ``--repeat``:
  ours        bridge.sim.simulate.ClosedLoop (FmuPlant + controller + logging), FMU load included;
  fmpy-raw    FMPy's public FMU2Slave API driving the same FMU over the same grid with the input
              precomputed (u1, u2 taken from our run): setReal, doStep, getReal per step;
  fmpy-sim    fmpy.simulate_fmu with that input as a structured array, output_interval = dt.
Prints control steps per second and the ratios ours / fmpy-raw and ours / fmpy-sim.

Run: .venv/bin/python benchmarks/bench_closed_loop.py [--repeat N] [--scenario NAME]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from fmpy import extract, read_model_description, simulate_fmu  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402

from bridge.config.scenario import load_scenario  # noqa: E402
from bridge.sim.simulate import ClosedLoop  # noqa: E402
from fmu_src.build import ensure_fmu  # noqa: E402

OUTPUTS = ("q1", "q2", "q1_dot", "lambda", "friction", "stuck")


def ours(scenario) -> tuple[float, dict]:
    loop = ClosedLoop(scenario)
    t0 = time.perf_counter()
    loop.run()
    return time.perf_counter() - t0, loop.valid_series()


def fmpy_raw(scenario, u1: np.ndarray, u2: np.ndarray) -> float:
    path = ensure_fmu(scenario.model, "2.0")
    t0 = time.perf_counter()
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = extract(str(path))
    try:
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        params = scenario.fmu_params()
        fmu.setReal([vr[k] for k in params], list(params.values()))
        fmu.exitInitializationMode()
        ins, outs = [vr["u1"], vr["u2"]], [vr[o] for o in OUTPUTS]
        dt = 1.0 / scenario.run["rate_hz"]
        rows = [fmu.getReal(outs)]
        for k in range(len(u1) - 1):
            fmu.setReal(ins, [u1[k], u2[k]])
            fmu.doStep(k * dt, dt)
            rows.append(fmu.getReal(outs))
        fmu.terminate()
        fmu.freeInstance()
    finally:
        shutil.rmtree(unzip, ignore_errors=True)
    return time.perf_counter() - t0


def fmpy_sim(scenario, t: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> float:
    path = ensure_fmu(scenario.model, "2.0")
    signals = np.array(list(zip(t, u1, u2)), dtype=[("time", float), ("u1", float), ("u2", float)])
    dt = 1.0 / scenario.run["rate_hz"]
    t0 = time.perf_counter()
    simulate_fmu(str(path), stop_time=float(t[-1]), output_interval=dt, input=signals,
                 start_values=scenario.fmu_params(), output=list(OUTPUTS), fmi_type="CoSimulation")
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="cartesian")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    steps = int(round(sc.run["duration_s"] * sc.run["rate_hz"]))
    best = {"ours": np.inf, "fmpy-raw": np.inf, "fmpy-sim": np.inf}
    for _ in range(args.repeat):
        wall, series = ours(sc)
        best["ours"] = min(best["ours"], wall)
        best["fmpy-raw"] = min(best["fmpy-raw"], fmpy_raw(sc, series["u1"], series["u2"]))
        best["fmpy-sim"] = min(best["fmpy-sim"],
                               fmpy_sim(sc, series["time"], series["u1"], series["u2"]))
    print(f"{args.scenario}: {steps} control steps at {sc.run['rate_hz']:g} Hz, "
          f"best of {args.repeat}")
    print(f"{'loop':10s} {'wall [s]':>9s} {'steps/s':>10s} {'us/step':>8s}")
    for name, wall in best.items():
        print(f"{name:10s} {wall:9.3f} {steps / wall:10.0f} {1e6 * wall / steps:8.2f}")
    print(f"ratio ours / fmpy-raw = {best['ours'] / best['fmpy-raw']:.2f}   "
          f"ours / fmpy-sim = {best['ours'] / best['fmpy-sim']:.2f}   (aim <= 1.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
