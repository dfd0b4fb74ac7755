"""``simulate --coupling``: the controller-then-plant step and the Jacobi step of co-simulation
masters, each against a plain restatement of its timing (module text of bridge/sim/closed_loop.py).

The reference loop below is written from the definitions, not from ClosedLoop: y(t_k) is
measured, u_k computed; sequential applies u_k over [t_k, t_k+1), parallel applies u_{k-1}
(u_{-1} = the initial command); a measured command (u2 of the adaptive law) is the one that
acted over [t_k-1, t_k) in sequential, the controller's previous command in parallel (what a
master's wire from the controller's u2 output back to its u2_applied input carries). With the
zero first exchange (FMPy's simulate_ssp) the plant applies 0 over [t_0, t_1) and the first
measurement is all zeros. Equality is bit for bit: the same arithmetic in the same order.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bridge.config.scenario import load_scenario, make_controller
from bridge.plant.plant_map import open_plant
from bridge.sim.simulate import ClosedLoop
from smc_hil.cli import main
from smc_hil.errors import UserError

SHORT = ["scenario.duration_s=0.3", "scenario.rate_hz=1000"]


def reference_loop(scenario, coupling: str, zero: bool = False) -> dict[str, list[float]]:
    """The closed loop from the definitions; columns time, outputs, the acting command, s."""
    ctl = make_controller(scenario)
    dt = 1.0 / scenario.run["rate_hz"]
    n = int(round(scenario.run["duration_s"] * scenario.run["rate_hz"]))
    acted = dict(ctl.initial_command())          # acted over [t_-1, t_0)
    if zero:
        acted = {name: 0.0 for name in acted}
    computed_last = dict(acted)
    rows: dict[str, list[float]] = {}
    with open_plant(scenario) as plant:
        plant.initialize(0.0)
        plant.set_inputs(acted)
        y = plant.outputs()
        for k in range(n + 1):
            echo = acted if coupling == "sequential" else computed_last
            seen = {name: 0.0 for name in y} if zero and k == 0 else y
            meas = {m: seen[m] if m in seen else echo[m] for m in ctl.measurement_names}
            computed = ctl.step(k * dt, meas, dt)
            acting = computed if coupling == "sequential" else computed_last
            computed_last = computed
            row = {"time": k * dt, **{c: y[c] for c in ctl.measurement_names if c in y},
                   **acting, **ctl.signals()}
            for key, value in row.items():
                rows.setdefault(key, []).append(value)
            if k < n:
                y = plant.step(k * dt, dt, acting)
            acted = dict(acting)
    return rows


@pytest.mark.parametrize("coupling", ["sequential", "parallel"])
@pytest.mark.parametrize("name", ["cartesian", "cartesian-adaptive", "friction-1dof"])
def test_closed_loop_equals_the_definition(name: str, coupling: str) -> None:
    sc = load_scenario(name, SHORT)
    series = ClosedLoop(sc, coupling=coupling).run()
    ref = reference_loop(sc, coupling)
    for column, values in ref.items():
        np.testing.assert_array_equal(series[column], np.array(values), err_msg=column)


@pytest.mark.parametrize("name", ["cartesian-adaptive", "friction-1dof"])
def test_zero_first_exchange_equals_the_definition(name: str) -> None:
    sc = load_scenario(name, SHORT)
    series = ClosedLoop(sc, coupling="parallel", first_exchange="zero").run()
    ref = reference_loop(sc, "parallel", zero=True)
    for column, values in ref.items():
        np.testing.assert_array_equal(series[column], np.array(values), err_msg=column)
    assert series[ClosedLoop(sc).commands[0]][0] == 0.0


def test_zero_first_exchange_needs_parallel() -> None:
    with pytest.raises(UserError, match="zero with parallel only"):
        ClosedLoop(load_scenario("cartesian", SHORT), first_exchange="zero")


def test_parallel_acts_one_period_later() -> None:
    """Row 0 of parallel applies u(0); row 1 applies the u_0 that sequential computed (and
    applied) at row 0 from the same y(t_0)."""
    sc = load_scenario("cartesian", SHORT)
    seq = ClosedLoop(sc).run()
    par = ClosedLoop(sc, coupling="parallel").run()
    u0 = make_controller(sc).initial_command()
    assert (par["u1"][0], par["u2"][0]) == (u0["u1"], u0["u2"])
    assert par["u1"][1] == seq["u1"][0] and par["u2"][1] == seq["u2"][0]
    assert not np.array_equal(par["q1"], seq["q1"])  # the delay changes the trajectory


def test_parallel_refuses_a_bus_channel() -> None:
    with pytest.raises(UserError, match="parallel"):
        ClosedLoop(load_scenario("cartesian", SHORT), coupling="parallel", channel=object())


def test_cli_coupling_recorded_and_checked(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", "cartesian", "--duration", "0.05", "--rate", "1000",
                 "--coupling", "parallel", "--no-progress", "--out", str(out)]) in (0, 6)
    assert json.loads((out / "metrics.json").read_text())["coupling"] == "parallel"
    capsys.readouterr()
    assert main(["simulate", "--scenario", "cartesian", "--coupling", "jacobi",
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--coupling" in err[0] and "parallel" in err[0]
    assert not (tmp_path / "x").exists()
