"""Cost of one 1 ms doStep (internal step 1e-5 s, 100 sub-steps) of ConstrainedRobot in slip:
bare C loop (same sources, no FMI layer) vs FmuPlant.step vs FMPy's public FMU2Slave/FMU3Slave
calls, all measured in this run; prints a table of microseconds per step and ratios to bare C.

Run: .venv/bin/python benchmarks/bench_fmu_step.py [--steps N]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.fmi3 import FMU3Slave  # noqa: E402

from bridge.plant.fmu_plant import FmuPlant  # noqa: E402
from fmu_src import build  # noqa: E402

MODEL, H, U1, U2 = "ConstrainedRobot", 1e-3, 4.0, 0.0   # u1 = 4 N keeps the robot sliding


def bare_c(n: int) -> float:
    """Mean ns per step of the C driver compiled from the FMU's own sources."""
    with tempfile.TemporaryDirectory() as tmp:
        src = build._stage(MODEL, "2.0", Path(tmp) / "fmu")
        exe = Path(tmp) / "driver"
        files = [build.MODELS[MODEL].c_source, *build.COMMON_SOURCES]
        subprocess.run(["gcc", "-O2", "-std=c99", f"-I{src}", str(build.C_DIR / "bench" / "driver.c"),
                        *[str(src / f) for f in files], "-o", str(exe), "-lm"], check=True)
        out = subprocess.run([str(exe), str(n), str(H), str(U1), str(U2)], capture_output=True,
                             text=True, check=True).stdout.split()
    return float(out[0]) * 1e-9


def fmu_plant(version: str, n: int) -> float:
    with FmuPlant(MODEL, version) as plant:
        plant.initialize()
        inputs = {"u1": U1, "u2": U2}
        t0 = time.perf_counter()
        for k in range(n):
            plant.step(k * H, H, inputs)
        return (time.perf_counter() - t0) / n


def raw_fmpy(version: str, n: int) -> float:
    path = build.ensure_fmu(MODEL, version)
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    ins, outs = [vr["u1"], vr["u2"]], [vr[o] for o in ("q1", "q2", "q1_dot", "lambda", "friction", "stuck")]
    unzip = extract(str(path))
    try:
        if version == "2.0":
            f = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier=MODEL, instanceName="b")
            f.instantiate()
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            f.exitInitializationMode()
            set_, get_ = f.setReal, f.getReal
        else:
            f = FMU3Slave(guid=md.instantiationToken, unzipDirectory=unzip, modelIdentifier=MODEL, instanceName="b")
            f.instantiate()
            f.enterInitializationMode(startTime=0.0)
            f.exitInitializationMode()
            set_, get_ = f.setFloat64, f.getFloat64
        t0 = time.perf_counter()
        for k in range(n):
            set_(ins, [U1, U2])
            f.doStep(k * H, H)
            get_(outs)
        dt = (time.perf_counter() - t0) / n
        f.terminate()
        f.freeInstance()
        return dt
    finally:
        shutil.rmtree(unzip, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    n = args.steps
    # The machine is shared: take the best of `--repeat` interleaved rounds for every row.
    c, plant, fmpy_ = float("inf"), {}, {}
    for _ in range(args.repeat):
        c = min(c, bare_c(n))
        for v in build.FMI_VERSIONS:
            plant[v] = min(plant.get(v, float("inf")), fmu_plant(v, n))
            fmpy_[v] = min(fmpy_.get(v, float("inf")), raw_fmpy(v, n))
    rows = [("bare C doStep loop (no FMI)", c)]
    for v in build.FMI_VERSIONS:
        rows += [(f"FmuPlant.step, FMI {v}", plant[v]), (f"FMPy set/doStep/get, FMI {v}", fmpy_[v])]
    print(f"{MODEL}: one doStep of {H * 1e3:g} ms, internal step 1e-5 s, {n} steps per row, "
          f"best of {args.repeat}")
    print(f"{'path':34s} {'us/step':>9s} {'x bare C':>9s}")
    for name, sec in rows:
        print(f"{name:34s} {sec * 1e6:9.2f} {sec / c:9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
