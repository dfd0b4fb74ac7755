"""Nothing a master does breaks the plant FMUs (issue 13) and no time is dropped (issue 12).

Every call sequence runs in a child process (``tests/fmi_child.py``) with a timeout, so a crash
is a return code and a hang is a timeout, not a dead test run.  Checked: the reproducers of the
issues, the declared ranges, Discard semantics (state and time kept), FMU states validated on
deserialization, the internal-step bound, stick/slip events beyond what a resolved step holds,
the located sign change of lambda, and random call sequences with extreme values (hypothesis).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_fmu import MODELS, VERSIONS
from fmpy import extract, read_model_description
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_models import Robot, robot_slip
from scipy.integrate import solve_ivp

from bridge.plant.fmu_plant import FmuPlant, PlantError
from fmu_src.build import PLATFORM_DIR
from fmu_src.variables import MODELS as TABLE

OK, DISCARD, ERROR = 0, 2, 3
CHILD = (Path(__file__).parents[1] / "fmi_child.py")
CASE_TIMEOUT_S = 30.0     # a hang of the FMU fails the case, not the run
STATE_HEADER, STATE_V = 10, 7   # cosim.c layout: header doubles, index of the velocity
HUGE = 1.7976931348623157e308
BOTH = pytest.mark.parametrize("version", VERSIONS)
EACH = pytest.mark.parametrize("model", MODELS)


@pytest.fixture(scope="module")
def binaries(built_fmus, tmp_path_factory) -> dict[tuple[str, str], str]:
    """(model, version) -> path of the unzipped shared library (unzipped once)."""
    root = tmp_path_factory.mktemp("fmus")
    out = {}
    for (model, version), fmu in built_fmus.items():
        d = root / f"{model}-{version}"
        extract(str(fmu), str(d))
        out[model, version] = str(d / "binaries" / PLATFORM_DIR[version] / f"{model}.so")
    return out


def vr(model: str, name: str) -> int:
    return TABLE[model].by_name()[name].vr


def run_calls(binary: str, model: str, version: str, calls: list[list]) -> dict:
    """Results and log of one call sequence in a fresh process; fails on a crash or a hang."""
    job = {"binary": binary, "version": version, "token": TABLE[model].token,
           "n_vr": len(TABLE[model].variables) + 1, "calls": calls}
    try:
        res = subprocess.run([sys.executable, str(CHILD)], input=json.dumps(job), capture_output=True,
                             text=True, timeout=CASE_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{model} FMI {version} hung (> {CASE_TIMEOUT_S} s) on {calls}")
    assert res.returncode == 0, f"{model} FMI {version} crashed ({res.returncode}) on {calls}: {res.stderr[-2000:]}"
    out = json.loads(res.stdout)
    out["messages"] = " | ".join(m for _, m in out["log"])
    return out


def start(version: str, t0: float = 0.0) -> list[list]:
    """The calls from instantiation into step mode."""
    return [["setup", t0], ["enter"], ["exit"]]


def finite(values) -> bool:
    return all(math.isfinite(x) for x in values)


# ---- the reproducers of issue 13 ------------------------------------------------------------

@EACH
@BOTH
def test_denormal_h_internal_is_refused_and_the_step_does_not_hang(binaries, model, version):
    calls = [["setup", 0.0], ["enter"], ["set", vr(model, "h_internal"), 5e-324], ["exit"], ["step", 1e-3]]
    out = run_calls(binaries[model, version], model, version, calls)
    statuses = [s for s, _ in out["results"]]
    assert statuses == [OK, OK, ERROR, OK, OK], out["messages"]
    assert "h_internal = 4.9406564584124654e-324 out of range: must be in [1e-09, 1]" in out["messages"]


@BOTH
def test_huge_input_never_gives_a_non_finite_output(binaries, version):
    """Issue 13: u1 = DBL_MAX, doStep, q1 was inf with status OK."""
    calls = [*start(version), ["set", 1, HUGE], ["step", 1e-3], ["get"]]
    out = run_calls(binaries["ConstrainedRobot", version], "ConstrainedRobot", version, calls)
    (set_status, _), (step_status, step), (get_status, values) = out["results"][3:]
    assert set_status == ERROR and "input u1 = 1.7976931348623157e+308 out of range" in out["messages"]
    assert step_status == OK and get_status == OK and finite(values)


@BOTH
def test_in_range_input_whose_step_diverges_is_discarded_and_the_state_kept(binaries, version):
    """u = 1e9 N on a milligram: 1e15 m/s2 would leave x2's declared range within the step."""
    model = "FrictionDrive1D"
    calls = [["setup", 0.0], ["enter"], ["set", vr(model, "m"), 1e-6], ["exit"], ["step", 1e-3],
             ["set", vr(model, "u"), 1e9], ["step", 1e-3], ["set", vr(model, "u"), 2.0], ["step", 1e-3]]
    out = run_calls(binaries[model, version], model, version, calls)
    statuses = [s for s, _ in out["results"]]
    assert statuses == [OK, OK, OK, OK, OK, OK, DISCARD, OK, OK], out["messages"]
    refused = out["results"][6][1]
    assert refused["last"] == 1e-3                                # lastSuccessfulTime: the step's start
    assert refused["after"] == refused["before"]                  # time, x1, x2 ... as before the call
    assert "FrictionDrive1D doStep(0.001, 0.001) refused (Discard): output x" in out["messages"]
    assert "inputs u = 1000000000; the state stays at t = 0.001" in out["messages"]
    assert out["results"][8][1]["after"][0] == 2e-3              # the next step continues from there


@EACH
@BOTH
@pytest.mark.parametrize("slot,value,reason", [
    ("h_internal", 0.0, "h_internal = 0 out of range"),
    ("velocity", math.nan, "velocity nan"),
    ("velocity", 5.0, "inconsistent"),      # mode says stuck, velocity says moving
])
def test_deserialized_state_is_validated(binaries, model, version, slot, value, reason):
    index = STATE_V if slot == "velocity" else STATE_HEADER + vr(model, slot)
    calls = [*start(version), ["step", 1e-3], ["save"], ["edit_state", -1, 0.0], ["edit_state", index, value],
             ["restore"], ["step", 1e-3], ["get"]]
    out = run_calls(binaries[model, version], model, version, calls)
    statuses = [s for s, _ in out["results"]]
    assert statuses[4:7] == [OK, OK, ERROR], out["messages"]    # the untouched bytes are accepted
    assert reason in out["messages"]
    assert statuses[7:] == [OK, OK, OK] and finite(out["results"][-1][1])


@EACH
@BOTH
def test_one_doStep_of_1000_s_is_refused_by_the_internal_step_bound(binaries, model, version):
    calls = [*start(version), ["step", 1000.0], ["step", 1e-3]]
    out = run_calls(binaries[model, version], model, version, calls)
    assert [s for s, _ in out["results"]] == [OK, OK, OK, DISCARD, OK], out["messages"]
    assert "refused (Discard): a step of 1000 s needs about 1000000" in out["messages"]
    assert "internal steps of h_internal = 1e-05 s, more than max_internal_steps = 1000000" in out["messages"]


@pytest.mark.parametrize("limit,status", [(1e5, OK), (99999.0, DISCARD)])   # 1 s = 1e5 steps of 1e-5 s
def test_max_internal_steps_sets_the_bound(binaries, limit, status):
    model, version = "FrictionDrive1D", "2.0"
    calls = [["setup", 0.0], ["enter"], ["set", vr(model, "max_internal_steps"), limit], ["exit"], ["step", 1.0]]
    out = run_calls(binaries[model, version], model, version, calls)
    assert [s for s, _ in out["results"]] == [OK, OK, OK, OK, status], out["messages"]


# ---- declared ranges ---------------------------------------------------------------------------

@EACH
@BOTH
def test_model_descriptions_declare_the_table_ranges(model, version, built_fmus):
    md = read_model_description(str(built_fmus[model, version]))
    declared = {v.name: (v.min, v.max) for v in md.modelVariables if v.causality != "independent"}
    table = {v.name: (v.lo, v.hi) for v in TABLE[model].variables}
    assert {n: tuple(None if x is None else float(x) for x in mm) for n, mm in declared.items()} == table
    assert all(None not in table[v.name] for v in TABLE[model].variables if v.kind != "output")


def _outside(lo: float, hi: float) -> list[float]:
    """A value just below lo and one just above hi."""
    return [lo - max(abs(lo), 1.0) * 1e-3, hi + abs(hi) * 1e-3]


@EACH
def test_every_parameter_and_input_outside_its_range_is_refused(binaries, model):
    version = "2.0"   # the check is in cosim.c, shared by both shims
    settable = [v for v in TABLE[model].variables if v.kind != "output"]
    calls = [["setup", 0.0], ["enter"]]
    calls += [["set", v.vr, x] for v in settable for x in _outside(v.lo, v.hi)]
    calls += [["set", v.vr, x] for v in settable for x in (v.lo, v.hi, v.start)]   # bounds included
    calls += [["exit"], ["step", 1e-3]]
    out = run_calls(binaries[model, version], model, version, calls)
    statuses = [s for s, _ in out["results"]]
    n_bad = 2 * len(settable)
    assert statuses[2:2 + n_bad] == [ERROR] * n_bad
    assert statuses[2 + n_bad:] == [OK] * (len(statuses) - 2 - n_bad), out["messages"]
    for v in settable:
        assert f"set: {v.kind} {v.name} = " in out["messages"]


# ---- issue 12: no time dropped, lambda sign changes located ---------------------------------

@BOTH
def test_more_events_than_a_resolved_step_holds_is_refused_not_dropped(version):
    """omega h_internal = 30: one internal step spans ~10 half periods of the spring, each a
    velocity reversal.  The old integrator stopped after 4 events and returned OK with the body
    still at rest; now the step is refused (Discard) with the model and time, state kept.  The
    resolved reference (h_internal 1e-5 s) shows that this interval really holds > 8 reversals."""
    params, h, u = {"k_s": 1e4, "m": 1.0}, 0.3, {"u": 1e4}
    with FmuPlant("FrictionDrive1D", version, {**params, "h_internal": 1e-5}) as fine:
        fine.initialize()
        v = np.array([fine.step(k * 1e-4, 1e-4, u)["x2"] for k in range(int(h / 1e-4))])
    s = np.sign(v[v != 0.0])
    assert np.count_nonzero(s[1:] != s[:-1]) > 8
    with FmuPlant("FrictionDrive1D", version, {**params, "h_internal": h}) as coarse:
        coarse.initialize()
        with pytest.raises(PlantError, match="returned Discard"):
            coarse.step(0.0, h, u)
        assert any("FrictionDrive1D doStep(0, 0.3) refused (Discard): more than 8 stick/slip events in "
                   "the internal step from t = 0" in m for m in coarse.messages), coarse.messages


def _lambda_crossing_case():
    """Slipping robot (b = 100 N.s/m, m1 != m2): lambda0 depends on the speed and crosses zero
    inside the first millisecond.  Reference: DOP853 piecewise, restarted at the located root."""
    p, u1, v0, h = Robot(b=100.0), 50.0, 0.1, 1e-3

    def lambda0(v: float, u2: float) -> float:
        drive = p.k * u1 - p.g_star - p.k * p.b * p.k * v
        return p.m_bar * drive / p.m_star + p.g_bar - u2

    u2 = lambda0(v0, 0.0) + 0.08          # lambda(0) < 0, about -0.08 N
    event = lambda t, y: lambda0(y[1], u2)
    event.terminal = True
    f = lambda t, y: [y[1], robot_slip(p, u1, u2, y[1], 1)[0]]
    first = solve_ivp(f, (0.0, h), [0.0, v0], method="DOP853", rtol=1e-13, atol=1e-15, events=event)
    t_cross, y_cross = first.t_events[0][0], first.y_events[0][0]
    rest = solve_ivp(f, (t_cross, h), y_cross, method="DOP853", rtol=1e-13, atol=1e-15)
    return p, u1, u2, v0, h, t_cross, rest.y[:, -1]


@BOTH
def test_lambda_sign_change_in_slip_is_located(version):
    """One RK4 step of 1 ms across the sign change: located and split, it is as accurate as a
    smooth step (|error| 3e-10 m/s); integrated across the kink of |lambda| it was 1.2e-6 m/s."""
    p, u1, u2, v0, h, t_cross, (q1, v) = _lambda_crossing_case()
    assert 0.3 * h < t_cross < 0.7 * h and robot_slip(p, u1, u2, v0, 1)[1] < 0.0
    with FmuPlant("ConstrainedRobot", version, {"b": p.b, "q1_dot_start": v0, "h_internal": h}) as plant:
        plant.initialize()
        out = plant.step(0.0, h, {"u1": u1, "u2": u2})
    assert out["lambda"] > 0.0
    assert abs(out["q1_dot"] - v) < 1e-8
    assert abs(out["q1"] - q1) < 1e-11


# ---- random call sequences with extreme values (hypothesis) --------------------------------

EXTREMES = [0.0, -0.0, 5e-324, -5e-324, 1e-300, 1e-9, 1e-5, 1e-3, 0.5, 1.0, 2.0, 1e3, 1e6 + 1, 1e9 + 1,
            1e12, HUGE, -1e-3, -1.0, -1e9, -HUGE, math.nan, math.inf, -math.inf]
STEPS = [1e-3, 1e-3, 1e-3, 1e-5, 0.1, 1.0, 1000.0, 5e-324, 0.0, -1e-3, math.nan, math.inf, HUGE]


def _calls(model: str) -> st.SearchStrategy:
    """A call sequence: often the way into step mode with a few values set, then any calls.
    Draws favour what breaks FMUs: steps, inputs and parameters set to the extremes."""
    n_vr = len(TABLE[model].variables) + 1
    settable = [v.vr for v in TABLE[model].variables if v.kind != "output"]
    inputs = [v.vr for v in TABLE[model].variables if v.kind == "input"]
    extremes = st.sampled_from(EXTREMES)
    values = st.one_of(extremes, extremes, st.floats(allow_nan=True, allow_infinity=True))
    refs = st.one_of(st.sampled_from(inputs), st.sampled_from(settable), st.integers(0, n_vr))
    # The FMU does what max_internal_steps allows: up to 1e9 steps of 1 ns is a legal request
    # for a second-long step.  Keep the requests that would take minutes out of the draw.
    limit = vr(model, "max_internal_steps")
    set_call = st.tuples(refs, values).map(
        lambda a: ["set", a[0], 1e9 + 1 if a[0] == limit and 1e7 < a[1] <= 1e9 else a[1]])
    step = st.sampled_from(STEPS).map(lambda h: ["step", h])
    edit = st.tuples(st.integers(0, STATE_HEADER + n_vr), values).map(
        lambda a: [["save"], ["edit_state", *a], ["restore"]])
    other = st.one_of(
        *[step.map(lambda c: [c])] * 6, *[set_call.map(lambda c: [c])] * 3, edit,
        st.sampled_from([["enter"], ["exit"], ["get"], ["terminate"], ["reset"], ["save"], ["restore"],
                         ["setup", -1.0], ["setup", 1e9], ["setup", HUGE]]).map(lambda c: [c]),
        st.tuples(st.sampled_from([0.0, 1e-3, 0.5, -1.0]), st.sampled_from(STEPS)).map(lambda a: [["step_at", *a]]))
    happy = st.lists(set_call, max_size=4).map(lambda sets: [["setup", 0.0], ["enter"], *sets, ["exit"]])
    return st.tuples(st.one_of(*[happy] * 5, st.just([])), st.lists(other, min_size=1, max_size=12)).map(
        lambda a: a[0] + [c for group in a[1] for c in group])


def check_sequence(out: dict, calls: list[list]) -> None:
    for (name, *_), (status, payload) in zip(calls, out["results"]):
        assert status in (-1, OK, DISCARD, ERROR), (name, status)
        if name == "get" and status == OK:
            assert finite(payload), (name, payload)
        if name in ("step", "step_at") and status == OK:
            assert payload["after"] is not None and finite(payload["after"]), payload
        if name in ("step", "step_at") and status == DISCARD:    # the state of the step's start
            assert payload["after"] == payload["before"], payload


@EACH
@BOTH
def test_random_call_sequences_never_crash_hang_or_report_non_finite_outputs(binaries, model, version):
    @settings(max_examples=30, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
    @given(_calls(model))
    def case(calls):
        check_sequence(run_calls(binaries[model, version], model, version, calls), calls)

    case()
