"""End to end: `smc-hil hil` runs the controller against two simulated CiA 402 drives and a
simulated force sensor on the embedded transport, and converges like `simulate`."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time

import can
import pytest
from cia402_helpers import SIM_CONFIG, hil_cfg, run_link

from bridge.can.transport import EmbeddedServer
from bridge.protocols.cia402.scaling import Allocation, AxisScaling

DURATION_S = 1.5


@pytest.fixture(scope="module")
def hil_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cia402-hil")
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(SIM_CONFIG),
                           "--duration", str(DURATION_S), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def test_hil_writes_the_outputs_of_any_hil_run(hil_run):
    for name in ("result.csv", "metrics.json", "trace.blf", "plant.csv", "controller.csv"):
        assert (hil_run / name).is_file(), name
    assert any((hil_run / "figures").iterdir())
    stats = json.loads((hil_run / "controller_stats.json").read_text())["cia402"]
    assert stats["stop_reason"] is None and stats["missed_cycles"] == 0
    assert stats["cycles"] == round(DURATION_S * 1000)


def test_hil_converges_like_simulate(hil_run):
    m = json.loads((hil_run / "metrics.json").read_text())
    # simulate on this scenario ends on the reference (q1 error ~1e-6 m, lambda = 6 N); over
    # CiA 402 the per-mille torque (0.01 N) and the sensor (1 mN) quantize u and lambda.
    assert abs(m["final_q1"] - m["final_q1_ref"]) < 1e-4
    assert abs(m["final_lambda"] - 6.0) < 0.05
    assert m["max_abs_s1_after_1s"] < 1e-3
    assert m["max_abs_s2_after_1s"] < 1e-3


def test_trace_holds_the_canopen_frames(hil_run):
    ids = {msg.arbitration_id for msg in can.BLFReader(str(hil_run / "trace.blf"))}
    # NMT, SYNC, EMCY-free run; TPDO1/2 of drives 1, 2 and TPDO1 of the sensor; RPDO1; SDO
    assert {0x000, 0x080, 0x181, 0x281, 0x182, 0x282, 0x183, 0x201, 0x202, 0x601, 0x581} <= ids


@pytest.mark.vcan
def test_cia402_over_vcan(vcan_channel):
    # Short and paced by SYNC: Python in the CI VM is ~25x slower, and its whole VM stalls for
    # seconds under load (3.4 s seen), so heartbeat supervision gets 60 s here: this test is
    # about the protocol over a kernel CAN socket, the heartbeat tests run on the host.
    cfg = hil_cfg(["cia402.heartbeat_timeout_s=60", "cia402.master_heartbeat_timeout_ms=60000"],
                  transport=("socketcan", vcan_channel))
    stats, cell, plant, served = run_link(cfg, cycles=100)
    assert stats["stop_reason"] is None and served == 100
    assert stats["drive_states"] == {"x": "SWITCH ON DISABLED", "y": "SWITCH ON DISABLED"}  # after close
    assert plant.q1 > 0.0


def _csv(path):
    with path.open(newline="") as fh:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(fh)]


def test_progress_counts_the_plant_cycles_seen_on_the_bus(hil_run):
    # The progress bar's counter (SYNCs after both drives report OPERATION ENABLED) ends where
    # the simulated plant's own step count ends (the shutdown's SYNCs included).
    m = json.loads((hil_run / "metrics.json").read_text())
    plant = json.loads((hil_run / "plant_stats.json").read_text())
    assert m["timing"]["bus_cycles"] == plant["cycles"] >= round(DURATION_S * 1000)


def test_result_holds_the_applied_per_mille_torques(hil_run):
    cfg = hil_cfg()
    result, plant = _csv(hil_run / "result.csv"), _csv(hil_run / "plant.csv")
    ctrl = _csv(hil_run / "controller.csv")
    assert len(result) == len(ctrl) == round(DURATION_S * 1000)
    assert [(r["u1"], r["u2"]) for r in result] == \
        [(p["u1_applied"], p["u2_applied"]) for p in plant[:len(result)]]
    # Applied = whole per-mille steps of each axis (through the allocation), not the command.
    alloc = Allocation(cfg["cia402"]["allocation"]["gamma"])
    quantum = {n: AxisScaling.from_config(cfg["cia402"]["drives"][n]).rated_force_N / 1000
               for n in ("x", "y")}
    per_mille = [alloc.forces(r["u1"], r["u2"])[n] / quantum[n] for r in result[::97] for n in quantum]
    assert per_mille == pytest.approx([round(p) for p in per_mille], abs=1e-6)
    assert any(abs(r["u1"] - c["u1_cmd"]) > 1e-6 for r, c in zip(result, ctrl))


def test_killed_controller_is_caught_by_the_drives_heartbeat_consumer(tmp_path):
    """The master process dies mid-run (SIGKILL: no NMT stop, no quick stop): the simulated
    drives miss its heartbeat for longer than 0x1016, take the 0x6007 reaction (quick stop),
    and the plant side ends on its own and reports it."""
    with EmbeddedServer(log_path=tmp_path / "server.log") as server:
        args = ["--config", str(SIM_CONFIG), "--set", "bus.embedded_server=hub",
                "--set", f"bus.port={server.port}",
                "--set", "cia402.master_heartbeat_timeout_ms=200", "--duration", "60"]
        cli = [sys.executable, "-m", "smc_hil.cli"]
        with open(tmp_path / "plant.log", "wb") as plant_log, \
                open(tmp_path / "controller.log", "wb") as ctrl_log:
            plant = subprocess.Popen([*cli, "cia402-sim", *args, "--out", str(tmp_path)],
                                     stdout=plant_log, stderr=subprocess.STDOUT)
            ctrl = subprocess.Popen([*cli, "controller", *args, "--out", str(tmp_path)],
                                    stdout=ctrl_log, stderr=subprocess.STDOUT)
            try:
                rows = tmp_path / "controller.csv"
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline and ctrl.poll() is None:
                    if rows.is_file() and rows.read_text().count("\n") > 200:
                        break
                    time.sleep(0.05)
                assert ctrl.poll() is None, (tmp_path / "controller.log").read_text()[-2000:]
                ctrl.kill()
                ctrl.wait()
                assert plant.wait(timeout=60) == 0
            finally:
                for proc in (plant, ctrl):
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    assert stats["ended"].startswith("master lost: drive 1: master heartbeat lost")
    assert stats["drive_states"] == {"x": "QUICK STOP ACTIVE", "y": "QUICK STOP ACTIVE"}
    assert len(stats["reactions"]) == 2
    assert all("> 0x1016 200 ms): 0x6007 = 3, OPERATION ENABLED -> QUICK STOP ACTIVE" in r
               for r in stats["reactions"])


#: --set values that put the run on the hub-less unix bus instead of the config's hub.
UNIX_BUS = ["--set", "bus.embedded_server=unix", "--set", "bus.channel="]


@pytest.mark.parametrize("bus", [[], UNIX_BUS], ids=["hub", "unix bus"])
def test_realtime_over_the_embedded_transport(tmp_path, bus):
    """timing.mode = realtime: every SYNC at an absolute deadline (late ones skip deadlines,
    never a burst). Loose checks only: the loop converges and the counts add up. Any share of
    missed deadlines is allowed here (a shared 2-core machine misses many; hil would exit 5):
    the timing figures belong to the benchmark, not to a test. On the unix bus the RPDOs
    leave with the SYNC and both sides read whole datagrams."""
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(SIM_CONFIG),
                           "--set", 'timing.mode="realtime"', "--set", "timing.max_miss_fraction=1.0",
                           *bus, "--duration", str(DURATION_S), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads((tmp_path / "metrics.json").read_text())
    stats = json.loads((tmp_path / "controller_stats.json").read_text())["cia402"]
    assert stats["stop_reason"] is None
    assert stats["cycles"] == round(DURATION_S * 1000)
    assert 0 <= stats["deadline_misses"] < stats["cycles"]
    assert stats["sync_lateness_us"]["p50_us"] is not None
    # every SYNC the master counted is one the simulated cell saw (the normal stop's SYNCs come
    # after the master's report: the quick-stop ramp, at most 1000 / 0x6085 s of SYNCs plus
    # max_state_syncs, then the disable walk, at most max_state_syncs)
    plant = json.loads((tmp_path / "plant_stats.json").read_text())
    c = hil_cfg()["cia402"]
    stop_syncs = round(1000 / c["quick_stop_deceleration"] * 1000) + 2 * c["max_state_syncs"]
    assert 0 <= plant["syncs"] - stats["syncs"] <= stop_syncs
    assert stats["missing_tpdos"] >= stats["missed_cycles"]
    assert abs(m["final_q1"] - m["final_q1_ref"]) < 1e-3
    assert abs(m["final_lambda"] - 6.0) < 0.1
    assert sum(stats["miss_causes"].values()) == stats["deadline_misses"]
    assert plant["cell_cycle_cpu_us"]["p50_us"] > 0 and plant["process_cpu_per_sync_us"] > 0


def test_lockstep_on_the_unix_bus_writes_the_csvs_of_the_hub_run(hil_run, tmp_path):
    """The unix bus carries the RPDOs with the SYNC and hands datagrams over whole: the same
    run, sample for sample, byte for byte."""
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(SIM_CONFIG),
                           *UNIX_BUS, "--duration", str(DURATION_S), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("controller.csv", "plant.csv"):
        assert (tmp_path / name).read_bytes() == (hil_run / name).read_bytes(), name

