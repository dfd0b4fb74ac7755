"""What the logs say acted is what acted, and the limits hold on the smc-dbc protocol (issue 12).

- ``[safety]`` is enforced on smc-dbc: the controller never sends a command beyond it, the
  plant refuses one from a controller that does not check, and the run exits 4 saying why;
- the measurement frames echo the command that acted over [t_k-1, t_k), in lockstep and in
  realtime (the adaptive law measures u2 from it), and result.csv's u is the applied one;
- controller.csv keeps the measured u2 and the commanded u2 apart;
- the plant leaves its stats and its original error even when its last status frame fails;
- the adaptive scenario over CAN: lockstep equals simulate, realtime converges as simulate.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from fixtures_bridge import rows, run_loops_in_process

from bridge.can import codec as cc
from bridge.can.bus_config import BusConfig
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.run_config import RunConfig
from bridge.config.scenario import load_scenario, make_controller
from bridge.core.goals import evaluate
from bridge.core.run_logs import merge_run_logs
from bridge.core.safety import SafetyMonitor
from bridge.plant.plant_map import make_plant
from bridge.protocols.smc_dbc.link import DbcPlantLink
from bridge.protocols.smc_dbc.plant_process import PlantLoop, PlantState
from bridge.sim.simulate import simulate
from smc_hil import exit_codes

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]
LIMIT_N = 0.5
SAFETY = {"max_abs_u1_N": LIMIT_N, "max_abs_u2_N": LIMIT_N, "max_rate_u1_N_per_s": 1e6,
          "max_rate_u2_N_per_s": 1e6, "q1_min_m": -10.0, "q1_max_m": 10.0}
SAFETY_SETS = [f"safety.{k}={v!r}" for k, v in SAFETY.items()]




def _cfg(virtual_bus_cfg: BusConfig, *items: str, duration_s: float = 0.2) -> dict:
    return load_hil_config(None, ["bus.transport=virtual",
                                  f"bus.channel={virtual_bus_cfg.channel}", *items], duration_s)


def _safety_config(tmp_path: Path) -> Path:
    text = Path(cc.DEFAULT_DBC).with_name("default.toml").read_text()
    path = tmp_path / "with-safety.toml"
    path.write_text(text + "\n[safety]\n" + "".join(f"{k} = {v!r}\n" for k, v in SAFETY.items()))
    return path


# -- [safety] on smc-dbc ---------------------------------------------------------------------
def test_hil_with_safety_never_commands_beyond_it_and_exits_went_safe(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([*SMC_HIL, "hil", "--config", str(_safety_config(tmp_path)),
                           "--duration", "0.3", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == exit_codes.WENT_SAFE, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "smc-hil: hil: went safe: controller: safety: |u1| = ")
    db = cc.Codec().frame(cc.COMMAND)
    commands = [db.decode(bytes(m.data)) for m in can.BLFReader(str(out / "trace.blf"))
                if m.arbitration_id == db.frame_id]
    assert all(abs(c["u1"]) <= LIMIT_N and abs(c["u2"]) <= LIMIT_N for c in commands)
    plant = json.loads((out / "plant_stats.json").read_text())
    assert plant["safe_reason"] == "controller stopped for safety"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["timing"]["controller_stop_reason"].startswith("safety: |u1|")
    applied = rows(out / "plant.csv")
    assert all(abs(r["u1_applied"]) <= LIMIT_N and abs(r["u2_applied"]) <= LIMIT_N for r in applied)


def test_a_run_that_went_safe_ends_when_every_side_holds_safe(tmp_path):
    """Realtime, 30 s asked: the controller trips [safety] in its first cycles and the plant
    follows into SAFE_ZERO; ``hil`` then ends the run (it stops the plant that holds safe)
    instead of pacing a safe plant to the end of --duration."""
    out = tmp_path / "run"
    proc = subprocess.run([*SMC_HIL, "hil", "--config", str(_safety_config(tmp_path)),
                           "--duration", "30", "--out", str(out), "--set", "timing.mode=realtime"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == exit_codes.WENT_SAFE, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines()[-1].startswith("smc-hil: hil: went safe: controller: safety:")
    assert json.loads((out / "stopped_by_hil.json").read_text()) == ["plant"]
    assert json.loads((out / "plant_stats.json").read_text())["safe_reason"] == "controller stopped for safety"
    last_k = max(int(r["k"]) for r in rows(out / "plant.csv"))
    assert last_k < 15000  # of 30 000 cycles: it did not run to the end


class UncheckedLink(DbcPlantLink):
    """A controller side that does not check [safety] (a foreign node on the bus)."""

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.safety = SafetyMonitor(None, self.period_s)


def test_plant_refuses_a_command_beyond_safety_from_an_unchecked_controller(tmp_path,
                                                                            virtual_bus_cfg):
    cfg = _cfg(virtual_bus_cfg, *SAFETY_SETS, "watchdog.command_cycles=100000")
    plant_status, ctrl_status = run_loops_in_process(tmp_path, cfg, PlantLoop, UncheckedLink)
    # the controller honours the plant's SAFE_ZERO (issue 20): it holds and exits 4 as well
    assert (plant_status, ctrl_status) == (exit_codes.WENT_SAFE, exit_codes.WENT_SAFE)
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    assert stats["safe_reason"].startswith("safety: |u1| = ")
    sent = rows(tmp_path / "controller.csv")
    assert max(abs(r["u1_cmd"]) for r in sent) > LIMIT_N  # it did try
    plant = rows(tmp_path / "plant.csv")
    assert all(abs(r["u1_applied"]) <= LIMIT_N and abs(r["u2_applied"]) <= LIMIT_N for r in plant)


# -- the echo and the logs -------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_measured_u2_is_the_command_that_acted_over_the_previous_interval(
        tmp_path, virtual_bus_cfg, fine_thread_switching, mode):
    cfg = _cfg(virtual_bus_cfg, f"timing.mode={mode}", "timing.command_max_age_cycles=2",
               "watchdog.command_cycles=100000", "watchdog.measurement_cycles=100000",
               "run.scenario=cartesian-adaptive", duration_s=0.3)
    assert run_loops_in_process(tmp_path, cfg, PlantLoop, DbcPlantLink) == (0, 0)
    plant = {int(r["k"]): r for r in rows(tmp_path / "plant.csv")}
    ctrl = rows(tmp_path / "controller.csv")
    echoed = [r["u2_meas"] for r in ctrl if int(r["k"]) >= 1]
    acted = [plant[int(r["k"]) - 1]["u2_applied"] for r in ctrl if int(r["k"]) >= 1]
    assert len(echoed) >= 5 and echoed == acted  # how many: the machine's load


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_result_u_is_what_the_plant_applied_row_by_row(tmp_path, virtual_bus_cfg,
                                                       fine_thread_switching, mode):
    cfg = _cfg(virtual_bus_cfg, f"timing.mode={mode}", "timing.command_max_age_cycles=2",
               "watchdog.command_cycles=100000", "watchdog.measurement_cycles=100000")
    assert run_loops_in_process(tmp_path, cfg, PlantLoop, DbcPlantLink) == (0, 0)
    plant, ctrl = rows(tmp_path / "plant.csv"), rows(tmp_path / "controller.csv")
    series = merge_run_logs(plant, ctrl, 1e-3)
    n = len(series["time"])
    assert n > 5
    for name in ("u1", "u2"):
        np.testing.assert_array_equal(series[name], [r[f"{name}_applied"] for r in plant[:n]])
        by_k = {int(r["k"]): r[f"{name}_cmd"] for r in ctrl}  # NaN where a cycle was skipped
        np.testing.assert_array_equal(series[f"{name}_cmd"], [by_k.get(k, np.nan) for k in range(n)])


def test_controller_csv_keeps_measured_and_commanded_u2_apart(tmp_path, virtual_bus_cfg):
    cfg = _cfg(virtual_bus_cfg, "run.scenario=cartesian-adaptive", duration_s=0.05)
    assert run_loops_in_process(tmp_path, cfg, PlantLoop, DbcPlantLink) == (0, 0)
    with (tmp_path / "controller.csv").open() as fh:
        header = next(csv.reader(fh))
    assert len(header) == len(set(header))
    assert {"q1_meas", "q1_dot_meas", "lambda_meas", "u2_meas", "u1_cmd", "u2_cmd"} <= set(header)
    ctrl = rows(tmp_path / "controller.csv")
    assert any(r["u2_meas"] != r["u2_cmd"] for r in ctrl)  # they are different quantities


# -- errors keep their cause -----------------------------------------------------------------
class FailingBus:
    """A transport whose every send fails, each time with a new message."""

    def __init__(self) -> None:
        self.sends = 0

    def send(self, msg) -> None:
        self.sends += 1
        raise OSError(f"send #{self.sends} failed")

    def recv(self, timeout_s: float):
        return None


def test_a_failing_last_status_frame_keeps_the_cause_and_the_stats(tmp_path, virtual_bus_cfg):
    cfg = _cfg(virtual_bus_cfg, duration_s=0.01)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    ctrl = make_controller(scenario)
    with make_plant(scenario) as plant:
        loop = PlantLoop(RunConfig.of(cfg), plant, FailingBus(), tmp_path, ctrl.measurement_names,
                         ctrl.command_names, ctrl.initial_command(), 10)
        with pytest.raises(OSError, match=r"send #1 failed"):
            loop.run()
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    assert stats["final_state"] == "FAULT"
    events = [json.loads(x) for x in (tmp_path / "plant_events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "report_failed" for e in events)


# -- [safety] in the in-process loop ---------------------------------------------------------
def test_simulate_with_a_position_window_stops_at_it_and_exits_went_safe(tmp_path):
    sets = [f"safety.{k}={v!r}" for k, v in {**SAFETY, "max_abs_u1_N": 50.0, "max_abs_u2_N": 50.0,
                                              "q1_max_m": 0.5}.items()]
    proc = subprocess.run([*SMC_HIL, "simulate", "--scenario", "cartesian", "--rate", "1000",
                           "--duration", "3", "--no-progress", "--out", str(tmp_path),
                           *[a for s in sets for a in ("--set", s)]],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == exit_codes.WENT_SAFE, proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "smc-hil: simulate: went safe: at t = ")
    stop = json.loads((tmp_path / "metrics.json").read_text())["safety_stop"]
    assert stop["reason"].startswith("safety: q1 = 0.5") and 0 < stop["k"] < 3000
    result = rows(tmp_path / "result.csv")
    assert len(result) == stop["k"] and all(r["q1"] <= 0.5 for r in result)


# -- the adaptive scenario over CAN ----------------------------------------------------------
def _hil(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SMC_HIL, "hil", "--out", str(out), "--set",
                           "run.scenario=cartesian-adaptive", *args],
                          capture_output=True, text=True, timeout=900)


def _adaptive_reference(config: str | None, duration_s: float):
    cfg = load_hil_config(config, ["run.scenario=cartesian-adaptive"], duration_s)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    codec = cc.Codec(RunConfig.of(cfg).dbc_path)
    series, _ = simulate(scenario, quantize_meas=codec.quantize_measurement,
                         quantize_cmd=codec.quantize_command)
    return series, scenario


def _converged(out: Path, scenario) -> object:
    result = rows(out / "result.csv")
    return evaluate({k: np.array([r.get(k, np.nan) for r in result]) for k in result[0]}, scenario)


def test_adaptive_scenario_in_lockstep_equals_simulate_and_converges(tmp_path):
    proc = _hil(tmp_path, "--duration", "5")
    assert proc.returncode == 0, proc.stderr[-2000:]
    ref, scenario = _adaptive_reference(None, 5.0)
    plant = rows(tmp_path / "plant.csv")
    for name in ("q1", "q1_dot", "lambda"):
        np.testing.assert_array_equal([r[name] for r in plant], ref[name], name)
    outcome = _converged(tmp_path, scenario)
    assert outcome.converged, outcome.reasons


def test_adaptive_scenario_converges_with_realtimes_one_cycle_of_delay():
    """Realtime HIL applies u_k from t_k+1 (one cycle of transport delay, docs/interfaces.md);
    simulate's parallel coupling applies u_{k-1} over [t_k, t_k+1): the same delay, on the
    simulated clock, so the claim is tested without the machine's load in it. The loop's delay
    is 2 tau instead of tau, so the O(tau^2) accuracy of the sub-optimal algorithm allows about
    4x the sequential loop's lambda error; q1 and lambda still meet the goals. Whether a realtime
    run holds its deadlines on a machine is benchmarks/bench_hil_realtime.py's figure."""
    config = str(Path(cc.DEFAULT_DBC).with_name("realtime.toml"))
    cfg = load_hil_config(config, ["run.scenario=cartesian-adaptive"], 5.0)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    delayed, _ = simulate(scenario, coupling="parallel")
    verdict = evaluate(delayed, scenario)
    assert verdict.converged, verdict.reasons
    ref, _ = simulate(scenario)
    window = ref["time"] >= ref["time"][-1] - scenario.data["goals"]["window_s"]
    sequential_error = np.max(np.abs(ref["lambda"] - ref["lambda_ref"])[window])
    checks = {c.name: c for c in verdict.checks}
    assert checks["lambda_tol"].value <= 4 * 1.5 * sequential_error, checks["lambda_tol"].text


def test_a_short_run_says_it_did_not_converge_in_one_line_and_in_metrics(tmp_path):
    proc = subprocess.run([*SMC_HIL, "hil", "--duration", "0.6", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == exit_codes.NOT_CONVERGED
    outcome = json.loads((tmp_path / "metrics.json").read_text())["outcome"]
    assert outcome["status"] == "did not converge" and outcome["converged"] is False
    line = proc.stderr.strip().splitlines()[-1]
    assert line == "smc-hil: hil: did not converge: " + "; ".join(outcome["reasons"])
    assert "lambda: max |lambda - lambda_ref| over the last 0.5 s is" in line


def test_commands_that_always_come_too_late_make_the_plant_go_safe(tmp_path, virtual_bus_cfg):
    """Realtime: every command three cycles old (max age 2) is dropped; after command_cycles
    such boundaries the plant latches SAFE_ZERO instead of holding u(0) for ever."""
    cfg = _cfg(virtual_bus_cfg, "timing.mode=realtime", "timing.command_max_age_cycles=2",
               "watchdog.command_cycles=5")
    loop = PlantLoop(RunConfig.of(cfg), None, None, tmp_path, ("q1", "q1_dot", "lambda", "u2"), ("u1", "u2"),
                     {"u1": 0.0, "u2": 0.0}, 100)
    loop.state.to(PlantState.RUNNING, k=0)
    loop.report = lambda k: None  # no bus in this test
    for k in range(4, 20):
        loop.offer(k - 4, {"u1": 1.0, "u2": 1.0})  # computed from y(t_k-4): 3 cycles too old
        loop.apply_at_boundary(k)
    assert loop.state.state is PlantState.SAFE_ZERO
    assert loop.safe_reason == "watchdog: no valid command for 5 cycles"
    assert loop.policy.counts["dropped_stale"] >= 5 and loop.policy.counts["on_time"] == 0
    loop.events.close()
