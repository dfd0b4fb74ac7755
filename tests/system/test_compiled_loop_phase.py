"""The compiled loop at an actuation phase (fmu_src/c/loop/loop.c step_plant) against the Python
loop: every column bit for bit, for every scenario and controller; the phase moves the result."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.config.scenario import CONTROLLER_KINDS, load_scenario, scenario_names
from bridge.sim.compiled_loop import CompiledLoop, make_loop
from bridge.sim.simulate import ClosedLoop

SHORT = ["scenario.duration_s=0.3"]


def _series(loop: ClosedLoop) -> dict[str, np.ndarray]:
    loop.run()
    assert loop.n == loop.steps + 1
    return loop.valid_series()


@pytest.mark.parametrize("phase", [0.3, 0.7])
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
@pytest.mark.parametrize("name", scenario_names())
def test_compiled_loop_at_a_phase_equals_the_python_loop_bit_for_bit(name, kind, phase):
    sc = load_scenario(name, SHORT)
    a = _series(ClosedLoop(sc, kind, actuation_phase=phase))
    b = _series(CompiledLoop(sc, kind, actuation_phase=phase))
    assert list(a) == list(b)
    for column in a:
        np.testing.assert_array_equal(b[column], a[column], err_msg=column, strict=True)


def test_the_phase_runs_compiled_and_changes_what_acts():
    sc = load_scenario("cartesian", SHORT)
    loop = make_loop(sc, engine="compiled", actuation_phase=0.5)
    assert type(loop) is CompiledLoop and loop.engine_fallback is None
    at_phase, at_zero = _series(loop), _series(CompiledLoop(sc))
    assert np.max(np.abs(at_phase["q1"] - at_zero["q1"])) > 0
