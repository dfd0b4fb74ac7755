"""A plant node written from docs/protocol.md alone (tests/independent_node.py: python-can and its
own CRC and packing, the FMU through FMPy) against ``smc-hil controller`` on a bus started by
``smc-hil bus`` (issue 20, item 5): in lockstep the loop converges and equals the project's own
run (``simulate`` with the codec's quantization, which lockstep ``hil`` equals bit for bit:
tests/system/test_hil.py); with every malformed frame the spec names, the controller counts each kind
as sent and the loop is unchanged; in realtime it converges where the machine keeps up."""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fixtures_bridge import simulate_quantized

from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.scenario import load_scenario, make_controller
from bridge.core.goals import evaluate
from fmu_src.build import ensure_fmu

REPO = Path(__file__).resolve().parents[2]
SMC = [sys.executable, "-m", "smc_hil.cli"]
NODE = [sys.executable, str(REPO / "tests" / "independent_node.py")]
SCENARIO = REPO / "hil_configs" / "scenarios" / "cartesian.toml"
#: Long enough for the cartesian loop to meet its goals at 1 kHz (1 s is not: lambda 1.2 N off).
DURATION_S = 2.0
#: The node's q1 against the project's run [m]: the same FMU stepped with the same commands;
#: any difference is a protocol disagreement (measured: 0, bit for bit).
Q1_BOUND_M = 1e-12
FAULT_CYCLES = (60, 700, 1300)
#: Realtime: more cycles than this left unserved is a machine stall (as in test_bus_faults).
STALL_CYCLES = 50


@pytest.fixture
def bus():
    proc = subprocess.Popen([*SMC, "bus"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    channel = None
    for line in proc.stdout:
        m = re.search(r"--set bus.channel=(\S+)", line)
        if m:
            channel = m.group(1)
            break
    assert channel, proc.stderr.read()
    yield channel
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)


def _initial() -> str:
    cfg = load_hil_config(None, (), DURATION_S)
    u0 = make_controller(load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
                         ).initial_command()
    return f"{u0['u1']!r},{u0['u2']!r}"


def _run(tmp_path: Path, channel: str, *node_args: str, sets=()) -> tuple[list[dict], dict]:
    fmu = ensure_fmu("ConstrainedRobot", "2.0")
    ctrl = subprocess.Popen([*SMC, "controller", "--set", f"bus.channel={channel}",
                             *(x for s in sets for x in ("--set", s)),
                             "--duration", str(DURATION_S), "--out", str(tmp_path / "c")],
                            cwd=REPO, stderr=subprocess.PIPE, text=True)
    node = subprocess.run([*NODE, "--channel", channel, "--fmu", str(fmu), "--scenario",
                           str(SCENARIO), "--initial", _initial(), "--duration", str(DURATION_S),
                           "--rows", str(tmp_path / "node.csv"), "--sent",
                           str(tmp_path / "sent.json"), *node_args],
                          capture_output=True, text=True, timeout=900)
    _, err = ctrl.communicate(timeout=900)
    assert node.returncode == 0, node.stderr[-3000:]
    assert ctrl.returncode == 0, err[-3000:]
    with (tmp_path / "node.csv").open() as fh:
        rows = [{k: float(v) if v else np.nan for k, v in r.items()} for r in csv.DictReader(fh)]
    return rows, json.loads((tmp_path / "c" / "controller_stats.json").read_text())


def _series(rows: list[dict], ref: dict) -> dict:
    """The node's measurements with the project's references, as the goals read them."""
    n = len(rows)
    return {"time": ref["time"][:n], "q1": np.array([r["q1"] for r in rows]),
            "lambda": np.array([r["lambda"] for r in rows]), "q1_ref": ref["q1_ref"][:n],
            "lambda_ref": ref["lambda_ref"][:n]}


def _scenario():
    cfg = load_hil_config(None, (), DURATION_S)
    return load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))


def _assert_equals_project(rows: list[dict]) -> None:
    ref = simulate_quantized(None, DURATION_S)
    assert len(rows) == len(ref["time"]) == round(DURATION_S * 1000) + 1
    q1 = np.array([r["q1"] for r in rows])
    assert np.max(np.abs(q1 - ref["q1"])) <= Q1_BOUND_M
    for name in ("q1_dot", "lambda"):
        np.testing.assert_allclose([r[name] for r in rows], ref[name], rtol=0, atol=1e-12)
    for name in ("u1", "u2"):
        np.testing.assert_array_equal([r[f"{name}_applied"] for r in rows[:-1]], ref[name][:-1])
    outcome = evaluate(_series(rows, ref), _scenario())
    assert outcome.converged, outcome.reasons


def test_a_node_from_the_spec_drives_the_controller_to_the_projects_own_run(tmp_path, bus):
    rows, stats = _run(tmp_path, bus)
    _assert_equals_project(rows)
    assert sum(stats["frames_rejected"].values()) == 0
    assert stats["final_state"] == "FINISHED" and stats["cycles"] == len(rows)


def test_every_malformed_frame_of_the_spec_is_counted_by_kind(tmp_path, bus):
    rows, stats = _run(tmp_path, bus, "--fault-cycles", *map(str, FAULT_CYCLES))
    sent = json.loads((tmp_path / "sent.json").read_text())
    assert set(sent) == {"unknown", "corrupted", "incomplete", "stale", "out_of_sequence",
                         "out_of_range", "repeated", "masquerade"}
    assert stats["frames_rejected"] == {k: sent.get(k, 0) for k in stats["frames_rejected"]}
    _assert_equals_project(rows)  # none of them changed the loop


def test_realtime_the_loop_converges_where_the_machine_keeps_up(tmp_path, bus):
    rows, stats = _run(tmp_path, bus, "--mode", "realtime",
                       sets=("timing.mode=realtime", "watchdog.measurement_cycles=200"))
    missed = len(rows) - stats["cycles"]  # measurements the controller never answered in time
    ref = simulate_quantized(None, DURATION_S)
    outcome = evaluate(_series(rows, ref), _scenario())
    if missed > STALL_CYCLES and not outcome.converged:  # the machine, not the protocol
        pytest.skip(f"controller served {stats['cycles']} of {len(rows)} cycles (machine "
                    f"stall): {outcome.reasons[0]}")
    assert outcome.converged, outcome.reasons
