"""The SmcController FMU (fmu_src/c/law.c) is the Python controller of controller/, bit for bit.

- Fed the same measurement sequence, the C law and the Python law give the same u1, u2, s1,
  s2, references and adaptive estimates -- the same doubles (compared by their bits), for every
  shipped scenario and controller kind, both FMI versions, and under hypothesis-drawn
  measurement sequences (flat stretches for the stuck mass included) and parameters (narrow
  limits for the saturation and anti-windup paths, every reference kind, adaptive on/off).
- Closed loop: the plant FMU and the controller FMU stepped controller-first by a small FMPy loop
  (FMPy's public FMU2Slave/FMU3Slave calls) give `simulate`'s series bit for bit.
- Hardening as the plant's: ranges and whole numbers, non-finite inputs, time, FMU state.

Why bit for bit is possible: law.c repeats every Python expression in Python's order, and
+ - * / sqrt are correctly rounded in IEEE 754; exp, cos, sin, pow are the same libm calls
that CPython's math module and ``**`` make (glibc here).
"""

from __future__ import annotations

import copy
import ctypes
import math
import random
import re
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest
from fixtures_fmu import RawFmu
from fmpy import extract, read_model_description
from fmpy.build import build_platform_binary
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.config.scenario import CONTROLLER_KINDS, Scenario, load_scenario, make_controller, scenario_names
from bridge.plant.fmu_controller import FmuController
from bridge.plant.fmu_plant import FmuPlant, PlantError
from bridge.sim.simulate import ClosedLoop
from fmu_src import controller_params
from fmu_src.build import FMI_HEADERS, ensure_fmu
from fmu_src.controller_map import controller_wiring
from fmu_src.variables import CONTROLLER_ENUMS, SMC_CONTROLLER

VERSIONS = ("2.0", "3.0")
SCENARIOS = scenario_names()
TABLE = SMC_CONTROLLER.by_name()


def bits(d: dict) -> dict:
    """Each value as its IEEE 754 bits (so -0.0 != 0.0 and NaN == NaN)."""
    return {k: float(v).hex() for k, v in d.items()}


@pytest.fixture(scope="module")
def unzipped():
    """version -> the SmcController FMU unzipped once (FmuPlant uses a directory in place)."""
    root = Path(tempfile.mkdtemp(prefix="smc_ctrl_test_"))
    dirs = {}
    for v in VERSIONS:
        dirs[v] = root / v
        extract(str(ensure_fmu("SmcController", v)), str(dirs[v]))
    yield dirs
    shutil.rmtree(root, ignore_errors=True)


def run_both(scenario, kind, version, unzip_dir, samples, dt):
    """Step the Python controller and the FMU with the same samples; return the first sample
    index where they differ with both sides' values, or None."""
    py = make_controller(scenario, kind)
    with FmuController(scenario, kind, version, fmu_path=unzip_dir) as c:
        assert c.measurement_names == py.measurement_names
        assert bits(c.initial_command()) == bits(py.initial_command())
        assert bits(c.signals()) == bits(py.signals())
        for k, meas in enumerate(samples):
            t = k * dt
            a, b = py.step(t, meas, dt), c.step(t, meas, dt)
            got, want = {**bits(b), **bits(c.signals())}, {**bits(a), **bits(py.signals())}
            if got != want:
                return k, want, got
    return None


def random_samples(names, n, seed):
    """n measurements: values of a few newtons/metres, every fourth sample repeating the last
    (a stuck mass: flat stretches the extremum detector must skip)."""
    rng = random.Random(seed)
    out, last = [], None
    for k in range(n):
        if last is not None and rng.random() < 0.25:
            out.append(dict(last))
            continue
        last = {n_: rng.uniform(-5.0, 5.0) * (10.0 if n_ == "lambda" else 1.0) for n_ in names}
        out.append(last)
    return out


# ---------------------------------------------------------------------------------------------
# Equality with the Python controller: every scenario, every kind, both FMI versions


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
@pytest.mark.parametrize("name", SCENARIOS)
def test_the_fmu_equals_the_python_controller_on_a_random_sequence(name, kind, version, unzipped):
    sc = load_scenario(name)
    names = make_controller(sc, kind).measurement_names
    dt = 1.0 / sc.run["rate_hz"]
    assert run_both(sc, kind, version, unzipped[version], random_samples(names, 3000, 17), dt) is None


def test_the_parameter_map_names_only_parameters_of_the_fmu():
    for name in SCENARIOS:
        for kind in CONTROLLER_KINDS:
            params = controller_params(load_scenario(name), kind)
            assert {TABLE[p].kind for p in params} == {"parameter"}, (name, kind)
            assert params["controller_kind"] == CONTROLLER_ENUMS["controller_kind"][kind]


# ---------------------------------------------------------------------------------------------
# hypothesis: random measurement sequences and parameters


def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def robot_data(draw, base: dict) -> dict:
    d = copy.deepcopy(base)
    for n in ("1", "2"):
        d["suboptimal"].update({f"V_M{n}": draw(_floats(0.1, 500.0)), f"alpha_star{n}": draw(_floats(0.01, 1.0)),
                                f"beta{n}": draw(_floats(0.0, 0.99))})
        d["smc1"][f"K{n}"] = draw(_floats(0.1, 50.0))
        d["super_twisting"].update({f"k1_{n}": draw(_floats(0.1, 50.0)), f"k2_{n}": draw(_floats(0.1, 200.0))})
        lo = draw(_floats(-20.0, 1.0))
        d["limits"].update({f"u{n}_min": lo, f"u{n}_max": lo + draw(_floats(0.01, 20.0))})  # often saturated
    d["pid"].update({k: draw(_floats(0.0, 500.0)) for k in ("kp1", "ki1", "kd1", "kp2", "ki2")})
    d["model"].update({"m1": draw(_floats(0.1, 5.0)), "m2": draw(_floats(0.1, 5.0)),
                       "gamma": draw(_floats(-2.0, 2.0)), "g": draw(_floats(0.0, 20.0))})
    d["surfaces"].update({"c": draw(_floats(0.1, 50.0)), "decoupling": draw(st.booleans()),
                          "adaptive": draw(st.booleans())})
    d["adaptation"].update({"gamma_m": draw(_floats(0.0, 10.0)), "gamma_g": draw(_floats(0.0, 20.0))})
    d["reference"].update({"kind": draw(st.sampled_from(["point-to-point", "reversing"])),
                           "q_f": draw(_floats(-5.0, 5.0)), "w": draw(_floats(0.1, 10.0)),
                           "q_0": draw(_floats(-1.0, 1.0)), "amplitude": draw(_floats(-1.0, 1.0)),
                           "frequency": draw(_floats(0.1, 20.0))})
    d["force_reference"].update({"kind": draw(st.sampled_from(["constant", "step", "ramp"])),
                                 "lambda_d": draw(_floats(-10.0, 10.0)), "lambda_end": draw(_floats(-10.0, 10.0)),
                                 "t_change": draw(_floats(0.0, 0.05)), "rate": draw(_floats(0.1, 1000.0))})
    d["initial"]["u2"] = draw(_floats(-30.0, 30.0))
    return d


@st.composite
def drive_data(draw, base: dict) -> dict:
    d = copy.deepcopy(base)
    d["suboptimal"].update({"V_M": draw(_floats(0.1, 500.0)), "alpha_star": draw(_floats(0.01, 1.0)),
                            "beta": draw(_floats(0.0, 0.99))})
    d["smc1"]["K"] = draw(_floats(0.1, 50.0))
    d["super_twisting"].update({"k1": draw(_floats(0.1, 50.0)), "k2": draw(_floats(0.1, 200.0))})
    d["pid"].update({k: draw(_floats(0.0, 500.0)) for k in ("kp", "ki", "kd")})
    lo = draw(_floats(-20.0, 1.0))
    d["limits"].update({"u_min": lo, "u_max": lo + draw(_floats(0.01, 20.0))})
    d["surfaces"]["c"] = draw(_floats(0.1, 50.0))
    d["reference"]["x_ref"] = draw(_floats(-5.0, 5.0))
    d["initial"]["u"] = draw(_floats(-30.0, 30.0))
    return d


def measurement_sequences(names: tuple[str, ...]):
    """Lists of measurements; an entry None repeats the previous one (a flat stretch)."""
    sample = st.fixed_dictionaries({n: _floats(-50.0, 50.0) for n in names})
    return st.lists(st.one_of(st.none(), sample), min_size=1, max_size=200).map(_fill)


def _fill(seq):
    out, last = [], None
    for m in seq:
        last = m if m is not None else (last or {})
        out.append(last)
    return [m for m in out if m]


ROBOT, DRIVE = load_scenario("cartesian-adaptive"), load_scenario("friction-1dof")
HYPO = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@HYPO
@given(data=robot_data(ROBOT.data), kind=st.sampled_from(CONTROLLER_KINDS),
       samples=measurement_sequences(("q1", "q1_dot", "lambda", "u2")),
       dt=st.sampled_from([1e-4, 1e-3, 2.5e-3]), version=st.sampled_from(VERSIONS))
def test_robot_law_equals_python_for_random_parameters_and_measurements(data, kind, samples, dt, version, unzipped):
    sc = Scenario("hypo", ROBOT.source, "robot", data)
    assert run_both(sc, kind, version, unzipped[version], samples, dt) is None


@HYPO
@given(data=drive_data(DRIVE.data), kind=st.sampled_from(CONTROLLER_KINDS),
       samples=measurement_sequences(("x1", "x2")),
       dt=st.sampled_from([1e-4, 1e-3, 2.5e-3]), version=st.sampled_from(VERSIONS))
def test_drive_law_equals_python_for_random_parameters_and_measurements(data, kind, samples, dt, version, unzipped):
    sc = Scenario("hypo", DRIVE.source, "drive", data)
    assert run_both(sc, kind, version, unzipped[version], samples, dt) is None


def test_the_saturation_paths_are_reached_and_equal(unzipped):
    """Narrow limits: every law spends samples on a limit (anti-windup: the integrators of
    super-twisting and PID stop), and the FMU still equals Python."""
    for kind in CONTROLLER_KINDS:
        sc = load_scenario("cartesian", ["limits.u1_min=1.0", "limits.u1_max=1.5",
                                         "limits.u2_min=-0.5", "limits.u2_max=0.5"])
        samples = random_samples(("q1", "q1_dot", "lambda"), 500, 3)
        py = make_controller(sc, kind)
        us = [py.step(k * 1e-3, m, 1e-3)["u1"] for k, m in enumerate(samples)]
        assert {1.0, 1.5} & set(us), kind   # the limit is hit
        assert run_both(sc, kind, "2.0", unzipped["2.0"], samples, 1e-3) is None


# ---------------------------------------------------------------------------------------------
# Closed loop: plant FMU + controller FMU, controller first, by FMPy's public calls = simulate


class Slave:
    """One FMU through FMPy's public FMU2Slave/FMU3Slave API, by variable name."""

    def __init__(self, path: Path, version: str, params: dict, unzip: Path) -> None:
        md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        extract(str(path), str(unzip))
        cls, token = (FMU2Slave, md.guid) if version == "2.0" else (FMU3Slave, md.instantiationToken)
        self.v2 = version == "2.0"
        self.f = cls(guid=token, unzipDirectory=str(unzip), modelIdentifier=md.coSimulation.modelIdentifier,
                     instanceName=md.coSimulation.modelIdentifier)
        self.f.instantiate()
        if self.v2:
            self.f.setupExperiment(startTime=0.0)
            self.f.enterInitializationMode()
        else:
            self.f.enterInitializationMode(startTime=0.0)
        self.set(params)
        self.f.exitInitializationMode()

    def set(self, values: dict) -> None:
        vrs, vals = [self.vr[n] for n in values], [float(v) for v in values.values()]
        (self.f.setReal if self.v2 else self.f.setFloat64)(vrs, vals)

    def get(self, names) -> dict:
        vals = (self.f.getReal if self.v2 else self.f.getFloat64)([self.vr[n] for n in names])
        return dict(zip(names, vals))

    def step(self, t: float, h: float) -> None:
        self.f.doStep(t, h)

    def close(self) -> None:
        self.f.terminate()
        self.f.freeInstance()


def fmpy_loop(sc, kind: str, ctrl_version: str, tmp: Path) -> dict[str, list[float]]:
    """Controller first, then the plant with its command: simulate's order."""
    meas, cmds, sigs = controller_wiring(sc.family)
    plant_version = sc.run["fmi_version"]
    plant = Slave(ensure_fmu(sc.model, plant_version), plant_version, sc.fmu_params(), tmp / "p")
    ctrl = Slave(ensure_fmu("SmcController", ctrl_version), ctrl_version, controller_params(sc, kind), tmp / "c")
    dt, n = 1.0 / sc.run["rate_hz"], int(round(sc.run["duration_s"] * sc.run["rate_hz"]))
    series: dict[str, list[float]] = {}
    try:
        applied = ctrl.get(list(cmds))                 # u(0), applied before the first sample
        plant.set(applied)
        plant_outs = [m for m in meas if m != "u2"]
        for k in range(n + 1):
            t = k * dt
            y = plant.get(plant_outs)
            ctrl.set({meas[m]: (y[m] if m in y else applied[m]) for m in meas})
            ctrl.step(t, dt)
            out = ctrl.get(list(cmds) + list(sigs))
            for name, value in {**y, **out}.items():
                series.setdefault(name, []).append(value)
            applied = {c: out[c] for c in cmds}
            if k < n:
                plant.set(applied)
                plant.step(t, dt)
    finally:
        plant.close()
        ctrl.close()
    return series


def assert_loop_equals_simulate(name: str, kind: str, version: str, duration: float | None, tmp_path):
    sc = load_scenario(name, [f"scenario.duration_s={duration}"] if duration else [])
    loop = ClosedLoop(sc, kind)
    loop.run()
    want = loop.valid_series()
    got = fmpy_loop(sc, kind, version, tmp_path)
    cols = ("q1", "q1_dot", "lambda", "u1", "u2", "s1", "s2") if sc.family == "robot" else ("x1", "x2", "u", "s")
    for c in cols:
        assert [x.hex() for x in want[c].tolist()] == [float(x).hex() for x in got[c]], (name, kind, c)


@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
@pytest.mark.parametrize("name", SCENARIOS)
def test_plant_fmu_and_controller_fmu_stepped_controller_first_equal_simulate(name, kind, tmp_path):
    assert_loop_equals_simulate(name, kind, "2.0", 0.2, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("name", SCENARIOS)
def test_the_closed_loop_equals_simulate_over_the_whole_scenario(name, version, tmp_path):
    assert_loop_equals_simulate(name, None, version, None, tmp_path)


# ---------------------------------------------------------------------------------------------
# Conformance and hardening


@pytest.mark.parametrize("version", VERSIONS)
def test_fmpy_validates_the_controller_fmu(version):
    assert validate_fmu(str(ensure_fmu("SmcController", version))) == []


@pytest.mark.parametrize("version", VERSIONS)
def test_the_model_description_is_the_table(version):
    md = read_model_description(str(ensure_fmu("SmcController", version)))

    def num(x):
        return None if x is None else float(x)

    got = {v.name: (v.valueReference, v.causality, v.unit, num(v.min), num(v.max))
           for v in md.modelVariables if v.name != "time"}
    assert got == {v.name: (v.vr, v.kind, v.unit, v.lo, v.hi) for v in SMC_CONTROLLER.variables}


def vr(name: str) -> int:
    return TABLE[name].vr


def initialized(version, unzip_dir, params=None) -> FmuPlant:
    fmu = FmuPlant("SmcController", version, params or {}, fmu_path=unzip_dir)
    fmu.initialize(0.0)
    return fmu


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("params, text", [
    ({"controller_kind": 1.5}, "controller_kind = 1.5 out of range: must be a whole number"),
    ({"controller_kind": 4.0}, "controller_kind = 4 out of range: must be in [0, 3]"),
    ({"V_M1": 0.0}, "V_M1 = 0 out of range: must be > 0"),
    ({"beta2": 1.0}, "beta2 = 1 out of range: must be in [0, 1)"),
    ({"u2_min": 5.0, "u2_max": 4.0}, "u2_max = 4 out of range: must be > u2_min"),
    ({"family": 1.0, "u2_min": 5.0, "u2_max": 4.0}, None),          # the drive has no channel 2
])
def test_parameters_are_checked_at_initialization(version, unzipped, params, text):
    fmu = FmuPlant("SmcController", version, params, fmu_path=unzipped[version])
    try:
        if text is None:
            fmu.initialize(0.0)
        else:
            with pytest.raises(PlantError):
                fmu.initialize(0.0)
            assert any(text in m for m in fmu.messages), fmu.messages
    finally:
        fmu.close()


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("value", [math.nan, math.inf, 2e9])
def test_a_non_finite_or_out_of_range_input_is_refused_and_changes_nothing(version, unzipped, value):
    with initialized(version, unzipped[version]) as fmu:
        raw = RawFmu(fmu)
        assert raw.set([vr("q1"), vr("lambda")], [1.0, value]) == 3     # Error
        assert any("input lambda" in m for m in fmu.messages), fmu.messages
        assert fmu.step(0.0, 1e-3, {})["s1"] == 0.0    # q1 = 1 was not taken either (q1d(0) = 0)


@pytest.mark.parametrize("version", VERSIONS)
def test_a_step_that_would_give_a_non_finite_output_is_discarded_with_the_state_kept(version, unzipped):
    with initialized(version, unzipped[version]) as fmu:
        fmu.step(0.0, 1e-3, {"lambda": 1e9})
        state = fmu.get_state()
        assert RawFmu(fmu).do_step(1e-3, 1e300) == 2                     # Discard: s2 = inf
        assert any("output s2 would not be finite" in m for m in fmu.messages), fmu.messages
        assert fmu.get_state() == state                                  # nothing changed
        assert math.isfinite(fmu.step(1e-3, 1e-3, {})["s2"])             # and it goes on


@pytest.mark.parametrize("version", VERSIONS)
def test_a_communication_point_off_the_fmu_time_is_an_error(version, unzipped):
    with initialized(version, unzipped[version]) as fmu:
        fmu.step(0.0, 1e-3, {})
        with pytest.raises(PlantError, match="does not match the FMU time"):
            fmu.step(5e-3, 1e-3, {})


@pytest.mark.parametrize("version", VERSIONS)
def test_a_restored_state_continues_exactly(version, unzipped, tmp_path):
    sc = load_scenario("cartesian-adaptive")
    samples = random_samples(("q1", "q1_dot", "lambda", "u2"), 400, 5)
    with FmuController(sc, None, version, fmu_path=unzipped[version]) as c:
        for k, m in enumerate(samples[:200]):
            c.step(k * 1e-4, m, 1e-4)
        state = c.fmu.get_state()
        first = [c.step((200 + k) * 1e-4, m, 1e-4) for k, m in enumerate(samples[200:])]
        c.fmu.set_state(state)
        c._time = 200 * 1e-4
        again = [c.step((200 + k) * 1e-4, m, 1e-4) for k, m in enumerate(samples[200:])]
    assert [bits(x) for x in first] == [bits(x) for x in again]


def _corrupt(state: bytes, index: int, value: float) -> bytes:
    b = bytearray(state)
    b[8 * index: 8 * index + 8] = bytes(ctypes.c_double(value))
    return bytes(b)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("index, value", [
    (6 + 8, 0.5),            # channel 1's has_prev flag: 0 or 1 only
    (6 + 0, math.nan),       # channel 1's command
    (6 + 0, 1e3),            # channel 1's command outside [u1_min, u1_max]
    (6 + 21, math.inf),      # mbar_hat
])
def test_a_corrupt_state_is_refused_and_changes_nothing(version, unzipped, index, value):
    with initialized(version, unzipped[version]) as fmu:
        fmu.step(0.0, 1e-3, {"q1": 0.1})
        state = fmu.get_state()
        fmu.step(1e-3, 1e-3, {"q1": 0.2})
        after = fmu.get_state()
        with pytest.raises(PlantError):
            fmu.set_state(_corrupt(state, index, value))
        assert fmu.get_state() == after


def test_docs_variable_table_is_the_table():
    text = (Path(__file__).resolve().parents[2] / "docs" / "controller-fmu.md").read_text()
    section = text.split("### SmcController variables\n", 1)[1].strip().split("\n\n", 1)[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()[2:]]

    def bound(x):
        return "" if x is None else repr(x)

    assert rows == [[f"`{v.name}`", str(v.vr), v.kind, v.unit, "" if v.kind == "output" else repr(v.start),
                     bound(v.lo), bound(v.hi), v.description] for v in SMC_CONTROLLER.variables]


@pytest.mark.parametrize("version", VERSIONS)
def test_value_references_agree_between_c_and_the_xml(version):
    with zipfile.ZipFile(ensure_fmu("SmcController", version)) as zf:
        enum = dict(re.findall(r"vr_(\w+) = (\d+),", zf.read("sources/vars.h").decode()))
        xml = ET.fromstring(zf.read("modelDescription.xml"))
    declared = {e.get("name"): e.get("valueReference")
                for e in xml.iter("ScalarVariable" if version == "2.0" else "Float64")}
    declared.pop("time", None)
    enum.pop("time")
    assert declared == enum == {v.name: str(v.vr) for v in SMC_CONTROLLER.variables}


def test_fmi3_binary_exports_every_header_function_and_nothing_else(tmp_path):
    wanted = set(re.findall(r"#define (fmi3\w+)\s+fmi3FullName", (Path(FMI_HEADERS) / "fmi3Functions.h").read_text()))
    extract(str(ensure_fmu("SmcController", "3.0")), str(tmp_path))
    library = tmp_path / "binaries" / "x86_64-linux" / "SmcController.so"
    nm = subprocess.run(["nm", "-D", "--defined-only", str(library)],
                        capture_output=True, text=True, check=True)
    assert set(re.findall(r" T (fmi3\w+)", nm.stdout)) == wanted


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
def test_fmpy_compile_rebuilds_the_controller_from_its_sources(version, tmp_path):
    """Delete the binary, rebuild it from sources/ with FMPy (cmake): the same commands."""
    unzip = tmp_path / "fmu"
    extract(str(ensure_fmu("SmcController", version)), str(unzip))
    shutil.rmtree(unzip / "binaries")
    (tmp_path / "cmake").mkdir()
    build_platform_binary(str(unzip), build_dir=str(tmp_path / "cmake"))
    rebuilt = tmp_path / "rebuilt.fmu"
    with zipfile.ZipFile(rebuilt, "w") as zf:
        for p in sorted(unzip.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(unzip).as_posix())
    sc = load_scenario("cartesian-adaptive")
    samples = random_samples(("q1", "q1_dot", "lambda", "u2"), 300, 11)
    results = []
    for path in (rebuilt, ensure_fmu("SmcController", version)):
        with FmuController(sc, None, version, fmu_path=path) as c:
            results.append([bits(c.step(k * 1e-4, m, 1e-4)) for k, m in enumerate(samples)])
    assert results[0] == results[1]


@pytest.mark.parametrize("version", VERSIONS)
def test_outputs_do_not_feed_through_and_reset_returns_to_u0(version, unzipped):
    with initialized(version, unzipped[version]) as fmu:
        u0 = fmu.outputs()
        fmu.set_inputs({"q1": 1.0, "lambda": 3.0})
        assert fmu.outputs() == u0                          # no doStep: the command is held
        fmu.step(0.0, 1e-3, {})
        assert fmu.outputs() != u0
        raw = RawFmu(fmu)
        assert raw.call("fmi2Reset", "fmi3Reset") == 0
        assert raw.do_step(0.0, 1e-3) == 3                  # reset: initialize again first
        assert any("illegal call sequence" in m for m in fmu.messages), fmu.messages


def test_a_missed_sample_is_filled_with_the_last_measurement(unzipped):
    """Realtime HIL after a lost measurement: step(t) later than the FMU's time fills the gap by
    one step with the last measurement, then samples at t -- what a Python controller stepped at
    both instants with that measurement gives."""
    sc = load_scenario("cartesian")
    m0, m1 = {"q1": 0.1, "q1_dot": 0.2, "lambda": 5.0}, {"q1": 0.3, "q1_dot": -0.1, "lambda": 7.0}
    py = make_controller(sc)
    py.step(0.0, m0, 1e-3)
    py.step(1e-3, m0, 2e-3)          # the gap [1 ms, 3 ms) with the last measurement
    want = py.step(3e-3, m1, 1e-3)
    with FmuController(sc, None, "2.0", fmu_path=unzipped["2.0"]) as c:
        c.step(0.0, m0, 1e-3)
        assert bits(c.step(3e-3, m1, 1e-3)) == bits(want)
