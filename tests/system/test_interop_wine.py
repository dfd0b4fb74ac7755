"""The win64 DLL of an FMU, run: under wine64 by a master cross-compiled with mingw-w64
(tests/wine/fmi2_master.c), every output after every step is bit-identical to the Linux
binary's on the same inputs (issue 22, item 18; until then the DLLs were only checked for their
exports, tests/system/test_interop_windows.py).

Both binaries are compiled from the FMU's own sources/ by gcc (Linux) and mingw-w64 gcc
(Windows) with the same flags; the inputs are raw doubles in a file, the outputs raw doubles
out, so the comparison is of bits, not of printed digits. Skips where mingw-w64 or wine64 is
not installed (apt-get install gcc-mingw-w64-x86-64 wine64), except under CI, which installs
both (.ci/run).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave

from fmu_src import build_windows
from fmu_src.build import FMI_HEADERS, build_fmu

MASTER_C = (Path(__file__).parents[1] / "wine") / "fmi2_master.c"
MODEL = "ConstrainedRobot"
IN_VR = (1, 2)  # u1, u2 [N]
OUT_VR = (3, 4, 5, 6, 7, 8)  # q1, q2, q1_dot, lambda, friction, stuck
STEP_S = 1e-3
N_STEPS = 1500


def _wine() -> str | None:
    return shutil.which("wine64") or next(
        (p for p in ("/usr/lib/wine/wine64", "/usr/bin/wine") if os.access(p, os.X_OK)), None)


def _inputs() -> np.ndarray:
    """u1, u2 [N] per step: a reversing tangential force and a varying normal force, so that the
    body sticks about a quarter of the steps (at each reversal) and slips in between."""
    t = np.arange(N_STEPS) * STEP_S
    return np.column_stack([3.0 * np.sin(2 * np.pi * 1.3 * t), -2.0 + 2.0 * np.cos(5.0 * t)])


def _linux_outputs(fmu: Path, inputs: np.ndarray, tmp: Path) -> np.ndarray:
    md = read_model_description(str(fmu))
    unzipped = extract(str(fmu), unzipdir=str(tmp / "linux"))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="linux")
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    rows = []
    for k, u in enumerate(inputs):
        slave.setReal(list(IN_VR), [float(v) for v in u])
        if k == 0:
            rows.append(slave.getReal(list(OUT_VR)))
        slave.doStep(currentCommunicationPoint=k * STEP_S, communicationStepSize=STEP_S)
        rows.append(slave.getReal(list(OUT_VR)))
    slave.terminate()
    slave.freeInstance()
    return np.array(rows, dtype=np.float64)


@pytest.mark.slow
def test_win64_dll_under_wine_gives_the_linux_binarys_outputs_bit_for_bit(tmp_path):
    cc, wine = build_windows.cross_compiler(), _wine()
    if cc is None or wine is None:
        if os.environ.get("CI", "").lower() not in ("", "0", "false", "no"):
            pytest.fail("CI installs gcc-mingw-w64-x86-64 and wine64 (.ci/run) but one is missing")
        pytest.skip("needs x86_64-w64-mingw32-gcc and wine64 "
                    "(apt-get install gcc-mingw-w64-x86-64 wine64)")
    fmu = build_fmu(MODEL, "2.0", tmp_path)
    assert build_windows.add_windows_binaries(fmu, MODEL, "2.0")
    with zipfile.ZipFile(fmu) as zf:
        dll = tmp_path / f"{MODEL}.dll"
        dll.write_bytes(zf.read(build_windows.dll_member(MODEL, "2.0")))
    master = tmp_path / "fmi2_master.exe"
    subprocess.run([cc, "-O2", "-std=c99", f"-I{FMI_HEADERS}", str(MASTER_C), "-static",
                    "-o", str(master)], check=True, capture_output=True, text=True)
    inputs = _inputs()
    (tmp_path / "in.bin").write_bytes(inputs.astype("<f8").tobytes())
    env = {**os.environ, "WINEPREFIX": str(tmp_path / "wineprefix"), "WINEDEBUG": "-all",
           "WINEDLLOVERRIDES": "mscoree,mshtml="}  # no Mono/Gecko installer dialogs
    guid = read_model_description(str(fmu)).guid
    proc = subprocess.run([wine, str(master), str(dll), guid, "file:///Z:/", repr(STEP_S),
                           str(len(IN_VR)), *map(str, IN_VR), str(len(OUT_VR)), *map(str, OUT_VR),
                           str(tmp_path / "in.bin"), str(tmp_path / "out.bin")],
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    windows = np.frombuffer((tmp_path / "out.bin").read_bytes(), "<f8").reshape(-1, len(OUT_VR))
    linux = _linux_outputs(fmu, inputs, tmp_path)
    assert windows.shape == linux.shape == (N_STEPS + 1, len(OUT_VR))
    stuck = linux[:, -1]
    assert 0 < stuck.sum() < len(stuck)  # the sequence crosses stick and slip: the test means it
    differ = np.flatnonzero((windows.view(np.uint64) != linux.view(np.uint64)).any(axis=1))
    assert differ.size == 0, f"{differ.size} rows differ, first at step {differ[:1]}"
