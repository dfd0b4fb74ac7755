"""Lockstep HIL at an actuation phase equals ``simulate --actuation-phase`` bit for bit (the
plant steps [t_k, a_k) with u_k-1 and [a_k, t_k+1) with u_k in both), and the phase changes
what acts: it is not the phase-0 run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_bridge import rows

from bridge.can import codec as cc
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.run_config import RunConfig
from bridge.config.scenario import load_scenario
from bridge.sim.simulate import simulate
from smc_hil import exit_codes

DURATION_S = 0.3
SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]


def run_hil(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SMC_HIL, "hil", "--out", str(out), *args], capture_output=True,
                          text=True, timeout=600)


def simulate_at_phase(phase: float, *sets: str) -> dict[str, np.ndarray]:
    cfg = load_hil_config(None, sets, DURATION_S)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    codec = cc.Codec(RunConfig.of(cfg).dbc_path)
    series, meta = simulate(scenario, quantize_meas=codec.quantize_measurement,
                            quantize_cmd=codec.quantize_command, actuation_phase=phase)
    assert meta["actuation_phase"] == phase
    return series


@pytest.mark.parametrize("phase, sets", [(0.4, ()), (0.3, ("run.scenario=cartesian-adaptive",))])
def test_lockstep_at_a_phase_equals_simulate_at_that_phase(tmp_path, phase, sets):
    args = [a for s in sets for a in ("--set", s)]
    proc = run_hil(tmp_path, "--duration", str(DURATION_S), "--set",
                   f"timing.actuation_phase={phase}", *args)
    assert proc.returncode == exit_codes.NOT_CONVERGED, proc.stderr[-2000:]  # 0.3 s: transient
    plant, ctrl = rows(tmp_path / "plant.csv"), rows(tmp_path / "controller.csv")
    ref = simulate_at_phase(phase, *sets)
    assert len(plant) == len(ctrl) == len(ref["time"]) == round(DURATION_S * 1000) + 1
    for name in ("q1", "q1_dot", "lambda"):
        np.testing.assert_array_equal([r[name] for r in plant], ref[name], name)
    for name in ("u1", "u2"):  # u_k, acting from a_k
        np.testing.assert_array_equal([r[f"{name}_applied"] for r in plant[:-1]], ref[name][:-1])
    for name in ("s1", "s2", "q1_ref", "lambda_ref"):
        np.testing.assert_array_equal([r[name] for r in ctrl], ref[name], name)
    at_zero = simulate_at_phase(0.0, *sets)
    assert np.max(np.abs(at_zero["q1"] - ref["q1"])) > 0  # the phase acted
