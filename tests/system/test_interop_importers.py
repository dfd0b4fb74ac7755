"""The plant FMUs under importers other than our own stepping loop.

Reference for every comparison: ``bridge.plant.fmu_plant.FmuPlant`` stepping the same FMU with the
same input held over each communication step. Tolerance: the importers compute the
communication points differently (libcosim from integer nanoseconds, FMPy as t0 + n h), so the
FMU sees times that differ in the last bits; outputs agree to ATOL.
"""

from __future__ import annotations

import math

import fmpy
import numpy as np
import pytest

from bridge.plant.fmu_plant import FmuPlant
from fmu_src.build import ensure_fmu

H_S = 1e-3           # communication step [s]
N_STEPS = 1500       # 1.5 s: several stick/slip transitions of the robot
ATOL = 1e-9          # [m], [m/s], [N]: far below any physical effect, far above round-off
ROBOT_OUTPUTS = ("q1", "q2", "q1_dot", "lambda", "friction", "stuck")


def robot_inputs(k: int) -> dict[str, float]:
    """u1 [N] drives q1 back and forth through stiction; u2 [N] keeps lambda positive."""
    t = k * H_S
    return {"u1": 8.0 * math.sin(2 * math.pi * t) + 2.0, "u2": 5.0 + 3.0 * math.cos(3.0 * t)}


def fmuplant_run(model: str, fmi_version: str, inputs, n: int,
                 names: tuple[str, ...] = ROBOT_OUTPUTS) -> np.ndarray:
    """Outputs ``names`` at t_1 .. t_n, stepping with inputs(k) held over [t_k, t_k+1)."""
    rows = []
    with FmuPlant(model, fmi_version) as plant:
        plant.initialize()
        for k in range(n):
            y = plant.step(k * H_S, H_S, inputs(k))
            rows.append([y[name] for name in names])
    return np.array(rows)


@pytest.fixture(scope="module")
def robot_reference() -> np.ndarray:
    return fmuplant_run("ConstrainedRobot", "2.0", robot_inputs, N_STEPS)


def test_reference_exercises_stick_and_slip(robot_reference) -> None:
    stuck = robot_reference[:, ROBOT_OUTPUTS.index("stuck")]
    assert 0 < stuck.sum() < len(stuck)  # both modes occur, so the comparison covers both


def libcosim_run(fmu: str, inputs, n: int) -> np.ndarray:
    # deferred: libcosimpy (libcosim's native library) only for its own runs
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.WARNING)  # its default prints every FMI call
    execution = CosimExecution.from_step_size(round(H_S * 1e9))  # libcosim steps in ns
    index = execution.add_local_slave(CosimLocalSlave(fmu_path=fmu, instance_name="robot"))
    refs = {v.name.decode(): v.reference for v in execution.slave_variables(index)}
    override, observer = CosimManipulator.create_override(), CosimObserver.create_last_value()
    assert execution.add_manipulator(override) and execution.add_observer(observer)
    out_refs = [refs[name] for name in ROBOT_OUTPUTS]
    rows = []
    for k in range(n):
        u = inputs(k)
        assert override.slave_real_values(index, [refs["u1"], refs["u2"]], [u["u1"], u["u2"]])
        assert execution.step(1), f"libcosim step {k} failed"
        rows.append(observer.last_real_values(index, out_refs))
    return np.array(rows)


def test_libcosim_fmi2_equals_fmpy(robot_reference) -> None:
    pytest.importorskip("libcosimpy")
    fmu = str(ensure_fmu("ConstrainedRobot", "2.0"))
    got = libcosim_run(fmu, robot_inputs, N_STEPS)
    np.testing.assert_allclose(got, robot_reference, rtol=0, atol=ATOL)


@pytest.mark.parametrize("fmi_version", ["2.0", "3.0"])
def test_simulate_fmu_with_input_equals_stepping(fmi_version, robot_reference) -> None:
    times = np.arange(N_STEPS + 1) * H_S
    signal = np.array([(t, *robot_inputs(k).values()) for k, t in enumerate(times)],
                      dtype=[("time", float), ("u1", float), ("u2", float)])
    result = fmpy.simulate_fmu(str(ensure_fmu("ConstrainedRobot", fmi_version)), start_time=0.0,
                               stop_time=times[-1], output_interval=H_S, input=signal,
                               output=list(ROBOT_OUTPUTS))
    assert len(result) == N_STEPS + 1
    got = np.array([[row[name] for name in ROBOT_OUTPUTS] for row in result[1:]])
    np.testing.assert_allclose(got, robot_reference, rtol=0, atol=ATOL)


def test_fmi3_equals_fmi2_under_stepping(robot_reference) -> None:
    got = fmuplant_run("ConstrainedRobot", "3.0", robot_inputs, N_STEPS)
    np.testing.assert_array_equal(got, robot_reference)
