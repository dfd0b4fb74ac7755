"""Direct feedthrough: every output read after an input is set reflects that input (no doStep
in between), and the ModelStructure dependencies declare exactly which outputs do."""

from __future__ import annotations

import pytest
from fixtures_fmu import MODELS, VERSIONS, RawFmu
from fmpy import read_model_description

from bridge.plant.fmu_plant import FmuPlant

CASES = [(m, v) for m in MODELS for v in VERSIONS]
H_S = 1e-3          # communication step of the warm-up [s]
INSTANT_S = 1e-9    # "an instant later": far below any time constant of the plants [s]
ATOL = 1e-6         # output change allowed over INSTANT_S [m], [m/s], [N]

#: (warm-up inputs held for n steps, inputs then set without stepping) per model; covers
#: stick that holds, breakaway at rest (at t0 and later), slip, and slip reversing its drive.
SITUATIONS = {
    "ConstrainedRobot": [
        ({"u1": 0.0, "u2": 0.0}, 0, {"u1": 3.0, "u2": 0.0}),    # t0: static friction holds
        ({"u1": 0.0, "u2": 0.0}, 0, {"u1": 8.0, "u2": 5.0}),    # t0: breakaway at once
        ({"u1": 3.0, "u2": 0.0}, 50, {"u1": 3.0, "u2": 5.0}),   # stuck, then normal force drops
        ({"u1": 8.0, "u2": 0.0}, 50, {"u1": -8.0, "u2": 3.0}),  # sliding, drive reversed
    ],
    "FrictionDrive1D": [
        ({"u": 0.0}, 0, {"u": 1.0}),      # t0: |u| <= Cs holds
        ({"u": 0.0}, 0, {"u": 3.0}),      # t0: breakaway at once
        ({"u": 1.0}, 50, {"u": -2.0}),    # stuck, then breakaway backwards
        ({"u": 3.0}, 50, {"u": -3.0}),    # sliding, drive reversed
    ],
}


def settle(plant: FmuPlant, warm: dict, n: int, now: dict) -> RawFmu:
    """Initialize, step n times with ``warm``, then set ``now`` without stepping."""
    plant.initialize()
    for k in range(n):
        plant.step(k * H_S, H_S, warm)
    raw = RawFmu(plant)
    assert raw.set([plant._vr[name] for name in now], list(now.values())) == 0
    return raw


@pytest.mark.parametrize("model,version", CASES)
@pytest.mark.parametrize("situation", range(4))
def test_outputs_after_set_equal_the_outputs_an_instant_later(model, version, situation) -> None:
    warm, n, now = SITUATIONS[model][situation]
    with FmuPlant(model, version) as plant:
        raw = settle(plant, warm, n, now)
        before = plant.outputs()
        assert raw.do_step(n * H_S, INSTANT_S) == 0
        after = plant.outputs()
    for name in plant.output_names:
        assert before[name] == pytest.approx(after[name], abs=ATOL), (name, before, after)


def probed_dependencies(model: str, version: str) -> dict[str, set[str]]:
    """output -> inputs whose change (without a step) changed that output, in any situation."""
    found: dict[str, set[str]] = {}
    for warm, n, now in SITUATIONS[model]:
        with FmuPlant(model, version) as plant:
            raw = settle(plant, warm, n, now)
            base = plant.outputs()
            for name in plant.input_names:
                for delta in (-5.0, 5.0):
                    assert raw.set([plant._vr[name]], [now[name] + delta]) == 0
                    y = plant.outputs()
                    for out in plant.output_names:
                        found.setdefault(out, set())
                        if y[out] != base[out]:
                            found[out].add(name)
                assert raw.set([plant._vr[name]], [now[name]]) == 0
                assert plant.outputs() == base   # a set fully undoes itself
    return found


@pytest.mark.parametrize("model,version", CASES)
def test_declared_dependencies_are_the_probed_ones(model, version, built_fmus) -> None:
    md = read_model_description(str(built_fmus[model, version]))
    declared = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
    assert all(set(u.dependenciesKind) <= {"dependent"} for u in md.outputs)
    assert declared == probed_dependencies(model, version)
