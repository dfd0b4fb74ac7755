"""Cost of one control-law step: the C law of the SmcController FMU against the Python law of
controller/, measured in one run -- bare C (the FMU's sources and its doStep without the FMI
layer), the FMU through FmuController.step (FMI 2.0 and 3.0, raw ctypes calls), and the Python
controller's step; prints microseconds per step and the ratio of each to bare C.

The scenarios are cartesian (sliding outputs (15)) and cartesian-adaptive ((16) with the
adaptation law), sub-optimal law, control period 1e-4 s; the measurements move every step.

Run: .venv/bin/python benchmarks/bench_controller_fmu.py [--steps N] [--repeat R]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.config.scenario import load_scenario, make_controller  # noqa: E402
from bridge.plant.fmu_controller import FmuController  # noqa: E402
from fmu_src import build  # noqa: E402

MODEL, DT = "SmcController", 1e-4


def bare_c(n: int, adaptive: bool) -> float:
    """Mean s per law step of the C driver compiled from the FMU's own sources."""
    with tempfile.TemporaryDirectory() as tmp:
        src = build._stage(MODEL, "2.0", Path(tmp) / "fmu")
        exe = Path(tmp) / "law_driver"
        files = [f for f in build.source_files(MODEL, "2.0") if not f.startswith("fmi")]
        subprocess.run(["gcc", "-O2", "-std=c99", f"-I{src}", str(build.C_DIR / "bench" / "law_driver.c"),
                        *[str(src / f) for f in files], "-o", str(exe), "-lm"], check=True)
        out = subprocess.run([str(exe), str(n), str(DT), "1" if adaptive else "0"], capture_output=True,
                             text=True, check=True).stdout.split()
    return float(out[0]) * 1e-9


def measurements(names: tuple[str, ...], n: int) -> list[dict[str, float]]:
    """The driver's measurement sequence (built before timing: not part of a step's cost)."""
    base = {"q1_dot": 0.01, "u2": 0.0}
    return [{**{k: v for k, v in base.items() if k in names}, "q1": 0.001 * (k % 100),
             "lambda": 6.0 + 0.001 * (k % 7)} for k in range(n)]


def timed(ctl, n: int) -> float:
    seq = measurements(ctl.measurement_names, n)
    t0 = time.perf_counter()
    for k, m in enumerate(seq):
        ctl.step(k * DT, m, DT)
    return (time.perf_counter() - t0) / n


def python_law(scenario, n: int) -> float:
    return timed(make_controller(scenario), n)


def fmu_law(scenario, version: str, n: int) -> float:
    with FmuController(scenario, None, version) as ctl:
        return timed(ctl, n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    n = args.steps
    for name in ("cartesian", "cartesian-adaptive"):
        sc = load_scenario(name)
        adaptive = sc.data["surfaces"]["adaptive"]
        best: dict[str, float] = {}
        # The machine is shared: the best of `--repeat` interleaved rounds for every row.
        for _ in range(args.repeat):
            rows = {"bare C law step (doStep, no FMI)": bare_c(n * 10, adaptive)}
            for v in build.FMI_VERSIONS:
                rows[f"FmuController.step, FMI {v}"] = fmu_law(sc, v, n)
            rows["Python controller.step"] = python_law(sc, n)
            best = {k: min(best.get(k, float("inf")), s) for k, s in rows.items()}
        c = best["bare C law step (doStep, no FMI)"]
        py = best["Python controller.step"]
        print(f"{name}: sub-optimal law, dt = {DT:g} s, {n} steps per row (bare C {n * 10}), "
              f"best of {args.repeat}")
        print(f"{'path':34s} {'us/step':>9s} {'x bare C':>9s}")
        for label, sec in best.items():
            print(f"{label:34s} {sec * 1e6:9.3f} {sec / c:9.1f}")
        print(f"Python / bare C = {py / c:.0f}; Python / FmuController (FMI 2.0) = "
              f"{py / best['FmuController.step, FMI 2.0']:.2f}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
