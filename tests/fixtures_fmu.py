"""Fixtures of the plant-FMU tests: built FMUs, a raw FMI caller and the FmuPlant leak check."""

from __future__ import annotations

import ctypes
import math
import tempfile
from pathlib import Path

import pytest

from bridge.plant.fmu_plant import OPEN_PLANTS, unzip_prefix
from fmu_src.build import ensure_fmu

MODELS = ("ConstrainedRobot", "FrictionDrive1D")
VERSIONS = ("2.0", "3.0")
INPUTS = {"ConstrainedRobot": ("u1", "u2"), "FrictionDrive1D": ("u",)}


def unzip_dirs() -> set[Path]:
    """This process's unzipped FMUs (other engineers' runs share /tmp: their PIDs differ)."""
    return set(Path(tempfile.gettempdir()).glob(unzip_prefix() + "*"))


@pytest.fixture(autouse=True)
def no_open_fmu_plants():
    """Fail a test that leaves an FmuPlant open or an unzipped FMU directory behind."""
    before, dirs_before = set(OPEN_PLANTS), unzip_dirs()
    yield
    leaked = [p for p in OPEN_PLANTS if p not in before]
    for p in leaked:
        p.close()
    assert not leaked, f"test left {len(leaked)} FmuPlant instance(s) open"
    left = unzip_dirs() - dirs_before
    assert not left, f"test left unzipped FMU directories: {sorted(map(str, left))}"


@pytest.fixture(scope="session")
def built_fmus():
    """model, version -> path of the cached build (built once per session)."""
    return {(m, v): ensure_fmu(m, v) for m in MODELS for v in VERSIONS}


def sine(amplitude: float, omega: float, offset: float = 0.0):
    return lambda t: offset + amplitude * math.sin(omega * t)


class RawFmu:
    """Direct FMI calls returning the raw status (for the bad-call tests), with captured log."""

    def __init__(self, plant) -> None:
        self.plant = plant
        self.dll = plant._fmu.dll
        self.c = ctypes.c_void_p(plant._fmu.component)
        self.v3 = plant.fmi_version == "3.0"

    def set(self, vrs, values) -> int:
        n = len(vrs)
        vr = (ctypes.c_uint * n)(*vrs)
        val = (ctypes.c_double * n)(*values)
        if self.v3:
            return self.dll.fmi3SetFloat64(self.c, vr, ctypes.c_size_t(n), val, ctypes.c_size_t(n))
        return self.dll.fmi2SetReal(self.c, vr, ctypes.c_size_t(n), val)

    def get(self, vrs) -> int:
        n = len(vrs)
        vr = (ctypes.c_uint * n)(*vrs)
        val = (ctypes.c_double * n)()
        if self.v3:
            return self.dll.fmi3GetFloat64(self.c, vr, ctypes.c_size_t(n), val, ctypes.c_size_t(n))
        return self.dll.fmi2GetReal(self.c, vr, ctypes.c_size_t(n), val)

    def do_step(self, t: float, h: float) -> int:
        if self.v3:
            b = (ctypes.c_bool * 3)()
            last = ctypes.c_double()
            return self.dll.fmi3DoStep(self.c, ctypes.c_double(t), ctypes.c_double(h), ctypes.c_bool(True),
                                       ctypes.byref(b, 0), ctypes.byref(b, 1), ctypes.byref(b, 2),
                                       ctypes.byref(last))
        return self.dll.fmi2DoStep(self.c, ctypes.c_double(t), ctypes.c_double(h), 1)

    def call(self, name2: str, name3: str) -> int:
        return getattr(self.dll, name3 if self.v3 else name2)(self.c)
