"""FMI behaviour of the plant FMUs: versions agree, state replay, stepping rules, bad calls."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from fixtures_fmu import INPUTS, MODELS, VERSIONS, RawFmu

from bridge.plant.fmu_plant import FmuPlant, PlantError
from fmu_src.variables import MODELS as TABLE

ERROR = 3
BOTH = pytest.mark.parametrize("version", VERSIONS)
EACH = pytest.mark.parametrize("model", MODELS)


def drive(model: str, t: float) -> dict[str, float]:
    if model == "ConstrainedRobot":
        return {"u1": 2.0 + 3.0 * math.sin(5 * t), "u2": math.cos(2 * t)}
    return {"u": 2.5 * math.sin(4 * t)}


def trajectory(plant: FmuPlant, model: str, k0: int, n: int, h: float = 1e-3) -> list[dict]:
    return [plant.step(k * h, h, drive(model, k * h)) for k in range(k0, k0 + n)]


@EACH
def test_fmi2_and_fmi3_give_identical_trajectories(model):
    out = {}
    for v in VERSIONS:
        with FmuPlant(model, v) as plant:
            plant.initialize()
            out[v] = trajectory(plant, model, 0, 1500)
    assert out["2.0"] == out["3.0"]
    assert any(o["stuck"] == 1.0 for o in out["2.0"]) and any(o["stuck"] == 0.0 for o in out["2.0"])


@EACH
@BOTH
def test_state_save_restore_replays_identically(model, version):
    with FmuPlant(model, version) as plant:
        plant.initialize()
        trajectory(plant, model, 0, 700)
        state = plant.get_state()
        first = trajectory(plant, model, 700, 300)
        plant.set_state(state)
        again = trajectory(plant, model, 700, 300)
    assert first == again


@BOTH
def test_any_positive_step_and_no_grid_drift(version):
    """Irregular communication steps reach the same state as 1 ms steps (grid t0 + n h)."""
    with FmuPlant("FrictionDrive1D", version, {"x2_start": 2.0}) as a, \
            FmuPlant("FrictionDrive1D", version, {"x2_start": 2.0}) as b:
        a.initialize(0.3)
        b.initialize(0.3)
        for k in range(1000):
            ya = a.step(0.3 + k * 1e-3, 1e-3, {"u": 0.2})
        rng = np.random.default_rng(1)
        edges = np.sort(np.concatenate([[0.3, 1.3], 0.3 + rng.uniform(0, 1, 57)]))
        for t0, t1 in zip(edges[:-1], edges[1:]):
            if t1 > t0:
                yb = b.step(t0, t1 - t0, {"u": 0.2})
    assert yb["x1"] == pytest.approx(ya["x1"], abs=1e-12)
    assert yb["x2"] == pytest.approx(ya["x2"], abs=1e-12)


# ---- bad calls: error status + log message, the process survives --------------------------

@pytest.fixture(params=[(m, v) for m in MODELS for v in VERSIONS], ids=lambda p: f"{p[0]}-{p[1]}")
def raw(request):
    model, version = request.param
    with FmuPlant(model, version) as plant:
        plant.initialize()
        yield RawFmu(plant), TABLE[model]


def assert_error(plant, status: int, text: str) -> None:
    assert status == ERROR
    assert any(text in m for m in plant.messages), plant.messages


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_rejected(raw, bad):
    r, m = raw
    vr = m.by_name()[INPUTS[m.name][0]].vr
    assert_error(r.plant, r.set([vr], [bad]), "is not a finite number")
    assert r.do_step(0.0, 1e-3) == 0   # the bad value was not taken


@pytest.mark.parametrize("step", [0.0, -1e-3, math.nan, math.inf])
def test_bad_step_size_rejected(raw, step):
    r, _ = raw
    assert_error(r.plant, r.do_step(0.0, step), "must be finite, step > 0")


def test_wrong_communication_point_rejected(raw):
    r, _ = raw
    assert r.do_step(0.0, 1e-3) == 0
    assert_error(r.plant, r.do_step(0.5, 1e-3), "does not match the FMU time")
    assert r.do_step(1e-3 + 1e-14, 1e-3) == 0   # within the tolerance


def test_unknown_value_reference_rejected(raw):
    r, _ = raw
    assert_error(r.plant, r.get([999]), "unknown value reference 999")
    assert_error(r.plant, r.set([999], [1.0]), "unknown value reference 999")


def test_parameter_in_step_mode_and_wrong_state_rejected(raw):
    r, m = raw
    assert_error(r.plant, r.set([m.by_name()["h_internal"].vr], [1e-4]), "cannot be set in state StepMode")
    assert_error(r.plant, r.call("fmi2ExitInitializationMode", "fmi3ExitInitializationMode"),
                 "illegal call sequence: expected state InitializationMode, actual state StepMode")
    assert r.call("fmi2Terminate", "fmi3Terminate") == 0
    assert_error(r.plant, r.do_step(0.0, 1e-3), "actual state Terminated")


BAD_PARAMS = {
    "ConstrainedRobot": [("m1", -1.0), ("m2", 0.0), ("mu", -0.1), ("mu_s", 0.1), ("v_s", 0.0),
                         ("b", -1.0), ("h_internal", 0.0)],
    "FrictionDrive1D": [("m", -1.0), ("k_s", -2.0), ("Cc", -1.0), ("Cs", 0.5), ("v_s", -0.1),
                        ("h_internal", 2.0)],
}


@BOTH
@pytest.mark.parametrize("model,name,value",
                         [(m, n, v) for m, pairs in BAD_PARAMS.items() for n, v in pairs])
def test_out_of_range_parameter_rejected_at_initialization(model, name, value, version):
    plant = FmuPlant(model, version, {name: value})
    try:
        with pytest.raises(PlantError, match=rf"parameter {name} = {value:.17g} out of range"):
            plant.initialize()
    finally:
        plant.close()


@BOTH
def test_painleve_parameters_rejected(version):
    plant = FmuPlant("ConstrainedRobot", version, {"m1": 10.0, "m2": 0.1, "gamma": 3.0, "mu": 2.0, "mu_s": 2.0})
    try:
        with pytest.raises(PlantError, match="Painleve"):
            plant.initialize()
    finally:
        plant.close()


@BOTH
def test_non_finite_parameter_rejected(version):
    plant = FmuPlant("ConstrainedRobot", version, {"gamma": math.nan})
    try:
        with pytest.raises(PlantError, match="not a finite number"):
            plant.initialize()
    finally:
        plant.close()


NULL_LOGGER = textwrap.dedent("""
    import ctypes, sys, tempfile
    from fmpy import extract
    from fmu_src.build import ensure_fmu
    from fmu_src.variables import MODELS
    model, version = sys.argv[1], sys.argv[2]
    d = tempfile.mkdtemp()   # removed by the test
    extract(str(ensure_fmu(model, version)), d)
    print(d)
    token = MODELS[model].token.encode()
    if version == "2.0":
        lib = ctypes.CDLL(d + f"/binaries/linux64/{model}.so")
        lib.fmi2Instantiate.restype = ctypes.c_void_p
        callbacks = (ctypes.c_void_p * 5)()          # logger, allocate, free, ... all NULL
        c = lib.fmi2Instantiate(b"x", 1, token, b"", ctypes.byref(callbacks), 0, 0)
        assert c is None, "instantiated without a logger"
        c = lib.fmi2Instantiate(b"x", 1, token, b"", None, 0, 0)
        assert c is None
    else:
        lib = ctypes.CDLL(d + f"/binaries/x86_64-linux/{model}.so")
        lib.fmi3InstantiateCoSimulation.restype = ctypes.c_void_p
        c = lib.fmi3InstantiateCoSimulation(b"x", token, b"", 0, 1, 0, 0, None, 0, None, None, None)
        assert c, "FMI 3 allows a NULL logMessage"
        c = ctypes.c_void_p(c)
        b = (ctypes.c_bool * 3)(); last = ctypes.c_double()
        assert lib.fmi3DoStep(c, ctypes.c_double(0), ctypes.c_double(1e-3), True, ctypes.byref(b, 0),
                              ctypes.byref(b, 1), ctypes.byref(b, 2), ctypes.byref(last)) == 3
        vr = (ctypes.c_uint * 1)(999); val = (ctypes.c_double * 1)()
        assert lib.fmi3GetFloat64(c, vr, 1, val, 1) == 3
        lib.fmi3FreeInstance(c)
    print("survived")
""")


@EACH
@BOTH
def test_null_logger_does_not_crash(model, version, built_fmus):
    res = subprocess.run([sys.executable, "-c", NULL_LOGGER, model, version], capture_output=True,
                         text=True, timeout=60)
    lines = res.stdout.split()
    if lines:
        shutil.rmtree(lines[0], ignore_errors=True)
    assert res.returncode == 0, res.stderr
    assert lines[-1] == "survived"
