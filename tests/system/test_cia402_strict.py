"""The project's CiA 402 master (`smc-hil controller`, bus.protocol cia402) facing a strict bench
written from docs/protocol-cia402.md alone (tests/strict_cia402_drive.py: canopen LocalNodes,
CiA 301 SDO and PDO-mapping rules enforced, RPDO data latched at SYNC) around the cartesian
plant FMU, on an in-process virtual bus, lockstep (and once realtime): the set-up passes every rule, the drives
reach OPERATION ENABLED, the loop meets the scenario's goals, the stop ramps; a drive fault, an
EMCY and a lost heartbeat each end in a quick stop and exit 4."""

from __future__ import annotations

import json
import time

import can
import pytest
from cia402_helpers import SIM_CONFIG, hil_cfg, new_channel
from strict_cia402_drive import DISABLED, ENABLED, QUICK_STOP, Axis, StrictBench

from bridge.config.scenario import load_scenario
from bridge.plant.plant_map import make_plant
from smc_hil.cli import main

AXIS = Axis(rated_torque_mNm=32, gear_ratio=1.0, lead_m=0.02, counts_per_rev=1048576)


def _run(tmp_path, duration_s, at_sync=None, sets=()):
    """`smc-hil controller` in this process against the strict bench; (exit status, bench,
    controller_stats.json)."""
    channel = new_channel()
    scenario = load_scenario("cartesian")
    with make_plant(scenario) as plant:
        bench = StrictBench(can.Bus(interface="virtual", channel=channel), plant,
                            scenario.fmu_params()["gamma"], {"x": AXIS, "y": AXIS})
        bench.at_sync = at_sync
        bus = bench.network.bus
        try:
            args = ["controller", "--config", str(SIM_CONFIG), "--set", "bus.transport=virtual",
                    "--set", f"bus.channel={channel}", "--duration", str(duration_s),
                    "--out", str(tmp_path)]
            for item in sets:
                args += ["--set", item]
            status = main(args)
        finally:
            bench.close()
            bus.shutdown()
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    return status, bench, stats


def test_the_strict_bench_is_configured_enabled_and_the_loop_converges(tmp_path):
    status, bench, stats = _run(tmp_path, 1.5)
    assert status == 0, stats["stop_reason"]
    nodes = (*bench.drives.values(), bench.sensor)
    assert [n.refusals for n in nodes] == [[], [], []]  # every CiA 301 rule met
    for node in nodes:  # SYNC objects in the CiA 301 order
        assert [(i, v) for i, s, v in node.writes if i in (0x1006, 0x1019)] == \
            [(0x1006, 0), (0x1019, 240), (0x1006, 1000)]
    assert bench.sensor.get(0x1017) == 50  # the sensor's heartbeat is produced (and watched)
    assert stats["cia402"]["cycles"] == 1500 and stats["cia402"]["missed_cycles"] == 0
    for drive in bench.drives.values():
        walk = [(a, b) for a, _, b in drive.transitions if a != b]
        assert walk[:3] == [(DISABLED, "READY TO SWITCH ON"), ("READY TO SWITCH ON", "SWITCHED ON"),
                            ("SWITCHED ON", ENABLED)]
        assert walk[3:] == [(ENABLED, QUICK_STOP), (QUICK_STOP, DISABLED)]  # the ramped stop
    rows = bench.rows
    assert rows[0]["u1"] == 0.0 and rows[1]["u1"] != 0.0  # the first command acts from t1


FAULT_AT_K = 300


def _at(k, action):
    def hook(bench):
        if bench.k == k and bench.released:
            action(bench)
    return hook


@pytest.mark.parametrize("kind", ["fault", "emcy", "heartbeat"])
def test_a_fault_of_the_strict_drive_gives_a_quick_stop_and_exit_4(tmp_path, kind):
    actions = {
        "fault": lambda b: b.drives["x"].fault(0x2310),
        "emcy": lambda b: b.drives["x"].node.emcy.send(0x4210, 0x08),
        "heartbeat": lambda b: b.drives["x"].node.nmt.stop_heartbeat(),
    }
    silenced = []

    def hook(bench):
        if bench.k == FAULT_AT_K and bench.released and not silenced:
            actions[kind](bench)
            silenced.append(time.monotonic())
        if silenced and kind == "heartbeat":
            time.sleep(0.002)  # the drive answers slowly: wall time for the 0.2 s timeout
    status, bench, stats = _run(tmp_path, 5.0, hook, ["cia402.heartbeat_ms=20",
                                                      "cia402.heartbeat_timeout_s=0.2"])
    assert status == 4
    reason = stats["stop_reason"]
    expected = {"fault": "drive x in FAULT (last EMCY: drive x: EMCY 0x2310",
                "emcy": "drive x: EMCY 0x4210",
                "heartbeat": "drive x: no heartbeat for "}[kind]
    assert reason.startswith(expected), reason
    y = bench.drives["y"]
    assert (ENABLED, 0x0002, QUICK_STOP) in y.transitions  # quick stop, not a cut
    assert y.state == DISABLED and bench.k < 5000


def test_the_strict_bench_converges_in_realtime(tmp_path):
    # Wall-clock SYNCs at 1 kHz; master and bench share this process (and 2 loaded cores), so
    # deadline misses are allowed here (the timing figures are the benchmark's): the subject is
    # that the master's realtime path meets a drive that latches at SYNC (one run here: 1215 of
    # 2260 deadlines missed, no cycle lost, goals met).
    status, bench, stats = _run(tmp_path, 1.5, sets=[
        'timing.mode="realtime"', "timing.max_miss_fraction=1.0", "timing.realtime_priority=0"])
    assert status == 0, stats["stop_reason"]
    assert [n.refusals for n in (*bench.drives.values(), bench.sensor)] == [[], [], []]
    assert stats["cia402"]["cycles"] == 1500
