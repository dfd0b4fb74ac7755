"""CiA 402 faults and safety: each one leads to the configured reaction and a clear report.

The simulated cell and the master link share an in-process virtual bus; the plant is the
MassOnLine test double (the reactions, not the physics, are under test here)."""

from __future__ import annotations

import time

import pytest
from cia402_helpers import hil_cfg, master_and_cell, run_link

from bridge.protocols.cia402 import state402 as sm
from bridge.protocols.cia402.link import Cia402PlantLink
from bridge.protocols.cia402.scaling import Allocation

FAULT_AT = ["cia402.sim.fault_axis=\"x\"", "cia402.sim.fault_at_s=0.1"]


def drive_states(cell):
    return {n: d.machine.state for n, d in cell.drives.items()}


def test_clean_run_serves_every_cycle_and_ends_disabled():
    stats, cell, plant, served = run_link(hil_cfg(), cycles=300)
    assert stats["stop_reason"] is None and served == 300
    # u_299 latched: the plant is at t_300; the normal stop's quick-stop ramp and disable walk
    # step it further (docs/protocol-cia402.md, "Stop")
    assert cell.k >= 300
    assert plant.steps[299][0] == pytest.approx(0.299)
    assert drive_states(cell) == {"x": sm.DISABLED, "y": sm.DISABLED}  # brought down on close


def test_drive_fault_quick_stops_the_others_and_names_the_emcy():
    cfg = hil_cfg(['cia402.sim.fault_kind="fault"', *FAULT_AT])
    stats, cell, plant, served = run_link(cfg, cycles=1000)
    assert stats["stop_reason"].startswith("drive x in FAULT")
    assert "EMCY 0x2310" in stats["stop_reason"]
    assert 100 <= served <= 103
    assert stats["drive_states"]["x"] == "FAULT"
    # y got the quick stop, then the shutdown walk on close
    assert cell.drives["y"].machine.state == sm.DISABLED
    assert cell.drives["x"].get(0x603F) == 0x2310


def test_fault_reset_recovers_and_the_run_completes():
    cfg = hil_cfg(['cia402.sim.fault_kind="fault"', *FAULT_AT, 'cia402.on_fault="reset"',
                   "cia402.fault_reset_attempts=1"])
    stats, cell, plant, served = run_link(cfg, cycles=400)
    assert stats["stop_reason"] is None
    assert stats["fault_resets"] == 1 and len(stats["recoveries"]) == 1
    assert "fault reset, enabled again" in stats["recoveries"][0]
    # the reset's SYNCs are plant periods: master and plant agree at the last cycle (the
    # normal stop's ramp steps the plant further)
    assert stats["cycles"] == 400 and cell.k >= 400
    assert cell.drives["x"].get(0x603F) == 0  # error code cleared by the reset


def test_fault_reset_attempts_are_limited():
    cfg = hil_cfg(['cia402.sim.fault_kind="fault"', *FAULT_AT, 'cia402.on_fault="reset"',
                   "cia402.fault_reset_attempts=0"])
    stats, *_ = run_link(cfg, cycles=400)
    assert stats["stop_reason"].startswith("drive x in FAULT")


@pytest.mark.parametrize("on_emcy", ["quick_stop", "log"])
def test_emcy_warning_reaction_is_configured(on_emcy):
    cfg = hil_cfg(['cia402.sim.fault_kind="emcy"', *FAULT_AT, f'cia402.on_emcy="{on_emcy}"'])
    stats, cell, plant, served = run_link(cfg, cycles=300)
    assert stats["emcy"] and "EMCY 0x2310" in stats["emcy"][0]
    if on_emcy == "quick_stop":
        assert stats["stop_reason"].startswith("drive x: EMCY 0x2310")
        assert served < 300
    else:
        assert stats["stop_reason"] is None and served == 300


def test_heartbeat_loss_stops_the_drives():
    cfg = hil_cfg(['cia402.sim.fault_kind="heartbeat_loss"', *FAULT_AT, "cia402.heartbeat_ms=10",
                   "cia402.heartbeat_timeout_s=0.1"])
    stats, cell, plant, served = run_link(cfg, cycles=100_000)
    assert stats["stop_reason"].startswith("drive x: no heartbeat for")
    assert stats["heartbeat_lost"]
    assert served < 100_000


def test_drive_applies_abort_connection_option_when_rpdos_stop(monkeypatch):
    cfg = hil_cfg(["cia402.sim.rpdo_timeout_syncs=5", "cia402.abort_connection_option=3"])
    silent_after = 50
    # The master keeps sending SYNC but no RPDO: the drive sees a lost connection (0x6007 = 3).
    original = Cia402PlantLink.send_command

    def send_until(self, k, cmd):
        if k < silent_after:
            original(self, k, cmd)

    monkeypatch.setattr(Cia402PlantLink, "send_command", send_until)
    stats, cell, plant, served = run_link(cfg, cycles=200)
    assert stats["stop_reason"] == "drive x left OPERATION ENABLED (now QUICK STOP ACTIVE)"
    assert served == silent_after + 5


@pytest.mark.parametrize("command,reason", [
    (lambda k: {"u1": 25.0, "u2": 0.0}, "safety: |u1| = 25 N > max_abs_u1_N = 20.0"),
    (lambda k: {"u1": 0.0, "u2": -21.0}, "safety: |u2| = 21 N > max_abs_u2_N = 20.0"),
    (lambda k: {"u1": 0.0 if k < 10 else 6.0, "u2": 0.0},
     "safety: |du1/dt| = 6000 N/s > max_rate_u1_N_per_s = 5000.0"),
])
def test_command_limit_violation_quick_stops(command, reason):
    stats, cell, plant, served = run_link(hil_cfg(), command=command, cycles=100)
    assert stats["stop_reason"] == reason
    assert served < 100


def test_position_window_violation_quick_stops():
    stats, cell, plant, served = run_link(hil_cfg(["safety.q1_max_m=0.01"]),
                                          command=lambda k: {"u1": 4.0, "u2": 0.0}, cycles=1000)
    assert stats["stop_reason"].startswith("safety: q1 = 0.01")
    assert "outside the window [-0.5, 0.01] m" in stats["stop_reason"]
    q1_at_stop = float(stats["stop_reason"].split("q1 = ")[1].split(" m")[0])
    assert 0.01 < q1_at_stop < 0.011  # caught within a cycle or two of leaving the window
    # (then the torque ramps down, 0x6085, and the frictionless test mass coasts on)


def test_dry_run_reads_only_and_prints_what_it_would_command(capsys):
    cfg = hil_cfg(["cia402.dry_run=true", "cia402.dry_run_cycles=5"])
    stats, cell, plant, served = run_link(cfg, cycles=1000)
    out = capsys.readouterr().out.splitlines()
    assert served == 5 and len(out) == 5
    assert out[0].startswith("dry-run k=0 meas q1=0 q1_dot=0 lambda=-1 u2=0 -> u1=2 N u2=3 N")
    assert "0x6071" in out[0]
    assert not cell.released and plant.steps == []  # never enabled: the plant never moved
    assert drive_states(cell) == {"x": sm.DISABLED, "y": sm.DISABLED}


def test_quick_stop_torque_is_a_ramp_that_stops_at_zero():
    assert [sm.quick_stop_torque(-300, 20_000.0, n * 1e-3, 6) for n in range(0, 17, 4)] == \
        [-300, -220, -140, -60, 0]
    assert sm.quick_stop_torque(300, 20_000.0, 0.001, 0) == 0  # option 0: torque off at once
    m = sm.DriveStateMachine()
    m.state = sm.QUICK_STOP
    m.quick_stop_done(6)
    assert m.state == sm.QUICK_STOP  # 5, 6 stay
    m.quick_stop_done(2)
    assert m.state == sm.DISABLED    # 1, 2 end in SWITCH ON DISABLED


def _axis_forces(cfg, plant):
    alloc = Allocation(cfg["cia402"]["allocation"]["gamma"])
    return [alloc.forces(inputs["u1"], inputs["u2"]) for _, inputs in plant.steps]


@pytest.mark.parametrize("option", [6, 2, 0])
def test_quick_stop_ramps_the_torque_down_at_the_configured_slope(option):
    slope = 50_000  # per mille of rated torque per second: 50 per mille per 1 ms step
    cfg = hil_cfg([f"cia402.quick_stop_option_code={option}", f"cia402.quick_stop_deceleration={slope}"])
    halt_at = 40
    command = lambda k: {"u1": 2.0, "u2": 3.0} if k < halt_at else {"u1": 30.0, "u2": 3.0}
    stats, cell, plant, served = run_link(cfg, command=command, cycles=200)
    assert stats["stop_reason"] == "safety: |u1| = 30 N > max_abs_u1_N = 20.0"
    rated = cell.drives["x"].scaling.rated_force_N
    x = [f["x"] for f in _axis_forces(cfg, plant)]
    held = x[halt_at - 1]  # u_39, the last command, is held over the quick stop's own SYNC
    assert x[halt_at] == pytest.approx(held, abs=1e-9)
    ramp = x[halt_at + 1:]
    if option == 0:  # torque off at the quick stop's SYNC: zero from the next period on
        assert cell.drives["x"].torque == 0 and all(abs(v) < 1e-9 for v in ramp)
        return
    step_N = slope / 1000 * rated / 1000 * 1e-3 * 1000  # 50 per mille of rated force per step
    expected, value = [], abs(held)
    while value > 1e-9:
        value = max(0.0, value - step_N)
        expected.append(value)
    # whole per mille, rounded toward zero: within one per mille of the exact line
    got = [abs(v) for v in ramp[:len(expected)]]
    assert got == pytest.approx(expected, abs=rated / 1000 + 1e-9)
    assert len(expected) >= 3 and all(abs(v) < 1e-9 for v in ramp[len(expected):])


def _heartbeat_cfg(overrides):
    # 300 ms: well above the scheduling stalls of a loaded 2-core machine (no false loss)
    return hil_cfg(["cia402.master_heartbeat_ms=10", "cia402.master_heartbeat_timeout_ms=300",
                    *overrides])


def _wait_for(predicate, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.005)
    return predicate()


@pytest.mark.parametrize("option,state", [(3, sm.QUICK_STOP), (1, sm.FAULT_REACTION),
                                          (2, sm.DISABLED)])
def test_drives_react_to_a_lost_master_heartbeat_as_0x6007_says(option, state):
    cfg = _heartbeat_cfg([f"cia402.abort_connection_option={option}"])
    with master_and_cell(cfg, period_s=1e-3) as (cell, link, _):
        link.start()
        for _ in range(20):
            link.exchange({"u1": 1.0, "u2": 1.0})
        assert cell.drives["x"].get(0x1016, 1) == (127 << 16) | 300
        assert not cell.reactions
        link.stop_heartbeat()  # the master dies: no heartbeat, no SYNC, no RPDO
        assert _wait_for(lambda: len(cell.reactions) == 2)
        assert {d.machine.state for d in cell.drives.values()} == {state}
        silent = [float(r.split("lost (")[1].split(" s")[0]) for r in cell.reactions]
        # never early (the report rounds to ms, so 0.300 is a silence just above 300 ms); late
        # only by the 5 ms poll plus scheduling, which a loaded shared machine stretches
        assert all(0.3 <= s < 0.3 + 2.0 for s in silent), silent
        assert f"0x6007 = {option:d}, OPERATION ENABLED -> {state}" in cell.reactions[0]
        if option == 1:
            assert cell.drives["x"].get(0x603F) == 0x8130  # EMCY: heartbeat error


def test_an_orderly_stop_is_no_lost_master():
    cfg = _heartbeat_cfg([])
    consumer_s = cfg["cia402"]["master_heartbeat_timeout_ms"] / 1000
    with master_and_cell(cfg, period_s=1e-3) as (cell, link, _):
        link.start()
        link.exchange({"u1": 1.0, "u2": 1.0})
        assert {d.consumer_s for d in cell.drives.values()} == {consumer_s}  # armed, watching
        link.stop()  # NMT pre-operational first, then the heartbeat stops
        # Only an absence can show it: twice the consumer time without a heartbeat.
        time.sleep(2 * consumer_s)
        assert cell.reactions == []
        assert {d.machine.state for d in cell.drives.values()} == {sm.DISABLED}
