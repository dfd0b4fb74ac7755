"""The compiled closed loop (bridge/sim/compiled_loop.py, fmu_src/c/loop/) against the Python
loop of ``simulate`` (the reference): every column bit for bit, for every scenario, controller
and coupling; the features it leaves to the Python loop fall back to it and say so."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sweep_specs import CRITERIA, faults_table

from bridge.can.codec import quantize_command, quantize_measurement
from bridge.config.scenario import CONTROLLER_KINDS, load_scenario, scenario_names
from bridge.plant.fmu_plant import PlantError
from bridge.sim import compiled_loop
from bridge.sim.compiled_loop import CompiledLoop, NeedsPython, make_loop, unsupported
from bridge.sim.simulate import ClosedLoop, progress_bar
from bridge.sweep import runner
from bridge.sweep.engine import payload_of, tasks_of
from bridge.sweep.spec import load_spec
from fmu_src.build import build_loop_library
from smc_hil.cli import main

SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]
#: Long enough for every law to switch many times, reach and chatter (0.3 s = 3000 cycles).
SHORT = ["scenario.duration_s=0.3"]
SAFETY = "\n[safety]\nmax_abs_u1_N = 50.0\nmax_abs_u2_N = 50.0\nmax_rate_u1_N_per_s = 1e9\n" \
         "max_rate_u2_N_per_s = 1e9\nq1_min_m = -10.0\nq1_max_m = 10.0\n"


def _both(scenario, kind, **kwargs) -> tuple[ClosedLoop, CompiledLoop]:
    py, c = ClosedLoop(scenario, kind, **kwargs), CompiledLoop(scenario, kind, **kwargs)
    py.run()
    c.run()
    return py, c


def _assert_bit_equal(py: ClosedLoop, c: CompiledLoop) -> None:
    a, b = py.valid_series(), c.valid_series()
    assert py.n == c.n == py.steps + 1
    assert list(a) == list(b)
    for name in a:                                  # every column, the paper's six among them
        np.testing.assert_array_equal(b[name], a[name], err_msg=name, strict=True)


@pytest.mark.parametrize("coupling", ["sequential", "parallel"])
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
@pytest.mark.parametrize("name", scenario_names())
def test_compiled_loop_equals_the_python_loop_bit_for_bit(name, kind, coupling):
    py, c = _both(load_scenario(name, SHORT), kind, coupling=coupling)
    _assert_bit_equal(py, c)


@pytest.mark.parametrize("name", ["cartesian", "friction-1dof"])
def test_compiled_loop_equals_the_python_loop_over_the_whole_scenario(name):
    sc = load_scenario(name, ["scenario.rate_hz=1000"])   # the full duration, at 1 kHz
    py, c = _both(sc, None)
    _assert_bit_equal(py, c)
    assert py.outcome().as_dict() == c.outcome().as_dict()


def test_metadata_is_the_python_loops_but_for_engine_and_wall_time():
    py, c = _both(load_scenario("cartesian-adaptive", SHORT), None)
    a, b = py.metadata(), c.metadata()
    assert (a.pop("engine"), b.pop("engine")) == ("python", "compiled")
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b


def _safety_scenario(tmp_path: Path) -> Path:
    base = Path(load_scenario("cartesian").source)
    path = tmp_path / "cartesian-safety.toml"
    path.write_text(base.read_text() + SAFETY)
    return path


def test_features_of_the_python_loop_only_fall_back_to_it(tmp_path):
    sc = load_scenario("cartesian", SHORT)
    quantized = make_loop(sc, engine="compiled", quantize_meas=quantize_measurement,
                          quantize_cmd=quantize_command)
    assert type(quantized) is ClosedLoop and quantized.engine_fallback == "quantization hooks"
    safe = make_loop(load_scenario(_safety_scenario(tmp_path), SHORT), engine="compiled")
    assert type(safe) is ClosedLoop and safe.engine_fallback == "a [safety] table"
    zero = make_loop(sc, engine="compiled", coupling="parallel", first_exchange="zero")
    assert zero.engine_fallback == "first exchange 'zero'"
    assert zero.metadata()["engine_fallback"] == "first exchange 'zero'"
    assert type(make_loop(sc, engine="compiled")) is CompiledLoop
    assert unsupported(ClosedLoop(sc)) is None
    with pytest.raises(NeedsPython, match=r"^--engine compiled: a \[safety\] table needs the "
                                          r"Python loop \(--engine python\)$"):
        CompiledLoop(load_scenario(_safety_scenario(tmp_path), SHORT))


def test_simulate_engine_compiled_writes_what_the_python_engine_writes(tmp_path):
    runs = {}
    for engine in ("python", "compiled"):
        out = tmp_path / engine
        proc = subprocess.run([*SMC_HIL, "simulate", "--scenario", "mass", "--duration", "0.5",
                               "--engine", engine, "--no-progress", "--out", str(out)],
                              capture_output=True, text=True, timeout=600)
        runs[engine] = (proc.returncode, (out / "result.csv").read_bytes(),
                        json.loads((out / "metrics.json").read_text()))
    assert runs["python"][:2] == runs["compiled"][:2]
    assert runs["compiled"][2]["engine"] == "compiled"


def test_a_compiled_run_with_its_progress_bar_equals_one_without():
    sc = load_scenario("cartesian-adaptive", SHORT)
    with_bar, without = CompiledLoop(sc, None), CompiledLoop(sc, None)
    with_bar.run(progress=True)
    without.run()
    _assert_bit_equal(without, with_bar)


def test_simulate_engine_compiled_shows_a_progress_bar_unless_no_progress(tmp_path, monkeypatch):
    asked = []

    def recording_bar(total, enabled):
        asked.append((total, enabled))
        return progress_bar(total, enabled)
    monkeypatch.setattr(compiled_loop, "progress_bar", recording_bar)
    base = ["simulate", "--scenario", "mass", "--duration", "0.2", "--engine", "compiled"]
    code = main([*base, "--out", str(tmp_path / "bar")])   # 6: too short to judge convergence
    assert asked == [(2001, True)]                 # 0.2 s at the scenario's 10 kHz: 2001 rows
    assert main([*base, "--no-progress", "--out", str(tmp_path / "quiet")]) == code
    assert asked == [(2001, True)]                 # no bar asked for
    assert (tmp_path / "bar" / "result.csv").read_bytes() == \
        (tmp_path / "quiet" / "result.csv").read_bytes()


def test_simulate_engine_compiled_says_when_it_runs_the_python_loop(tmp_path):
    proc = subprocess.run([*SMC_HIL, "simulate", "--scenario", str(_safety_scenario(tmp_path)),
                           "--duration", "0.2", "--engine", "compiled", "--no-progress",
                           "--out", str(tmp_path / "run")], capture_output=True, text=True,
                          timeout=600)
    assert ("smc-hil: simulate: --engine compiled: a [safety] table needs the Python loop; "
            "running it") in proc.stderr
    meta = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert (meta["engine"], meta["engine_fallback"]) == ("python", "a [safety] table")


def test_a_refused_step_stops_both_loops_at_the_same_row():
    # 50 Hz with h_internal = 1e-8 s: 2e6 internal steps per step, over max_internal_steps
    sc = load_scenario("cartesian", ["scenario.rate_hz=50", "plant.h_internal=1e-8", *SHORT])
    loops = [ClosedLoop(sc), CompiledLoop(sc)]
    for loop in loops:
        with pytest.raises(PlantError, match="max_internal_steps"):
            loop.run()
    assert loops[0].n == loops[1].n == 1
    np.testing.assert_array_equal(loops[1].valid_series()["u1"], loops[0].valid_series()["u1"])


def test_a_parameter_the_plant_refuses_is_a_plant_error_naming_it():
    sc = load_scenario("cartesian", ["plant.mu=0.2", "plant.mu_s=0.1", *SHORT])
    with pytest.raises(PlantError, match=r"plant: initialization at cycle 0: .*mu_s"):
        CompiledLoop(sc).run()


def test_the_library_exports_the_loop_and_no_model_function(tmp_path):
    lib = build_loop_library("ConstrainedRobot", tmp_path)
    names = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True,
                           text=True, check=True).stdout.split()
    exported = {n for n in names if n.isidentifier() and not n.startswith("_")} - {"T", "W", "B", "D"}
    sides = {f"{s}_{f}" for s in ("plant", "ctl")
             for f in ("create", "set", "get", "step", "message", "free")}
    assert exported == sides | {"smcLoopRun"}


SWEEP = """
[sweep]
scenario = "cartesian"
seed = 3
draws = 1
[fixed.scenario]
duration_s = 0.2
rate_hz = 2000.0
[axes."suboptimal.V_M1"]
values = [50.0, 70.0]
"""


def _sweep_rows(tmp_path: Path, text: str, loop: str) -> list[dict]:
    path = tmp_path / f"{loop}.toml"
    path.write_text(text + f'[engine]\nloop = "{loop}"\n' + CRITERIA)
    spec = load_spec(path)
    return runner.run_batch(payload_of(spec), tasks_of(spec, set()), spec.criteria)


def _figures(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("wall_s", "cpu_s", "wall_time_s", "engine")}


def test_sweep_rows_of_the_compiled_loop_equal_the_python_loops(tmp_path):
    compiled, python = _sweep_rows(tmp_path, SWEEP, "compiled"), _sweep_rows(tmp_path, SWEEP, "python")
    assert [r["engine"] for r in compiled] == ["compiled"] * 2
    assert [r["engine"] for r in python] == ["python"] * 2
    assert [_figures(r) for r in compiled] == [_figures(r) for r in python]


def test_sweep_runs_with_faults_fall_back_to_the_python_loop(tmp_path):
    rows = _sweep_rows(tmp_path, SWEEP + faults_table(loss_probability=0.05), "compiled")
    assert all(r["error"] is None for r in rows)
    assert {(r["engine"], r["engine_fallback"]) for r in rows} == {("python", "a bus channel ([faults])")}
    assert all(r["channel.frames_lost"] > 0 for r in rows)
