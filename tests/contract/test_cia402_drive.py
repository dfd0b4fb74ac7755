"""CiA 402: drive-side state machine, scaling, and a master bringing simulated drives up over
an in-process virtual bus (canopen LocalNode drives, BaseNode402 master)."""

from __future__ import annotations

import math

import can
import pytest
from cia402_helpers import hil_cfg, master_and_cell

from bridge.protocols.cia402 import state402 as sm
from bridge.protocols.cia402.run_view import Cia402RunView
from bridge.protocols.cia402.scaling import Allocation, AxisScaling


def test_state_machine_walks_up_and_down():
    m = sm.DriveStateMachine()
    m.power_on()
    assert m.state == sm.DISABLED
    # One sequence (each step starts where the last ended): compared whole, a wrong step shows
    # the walk around it.
    walk = [m.apply(cw) for cw in (0x06, 0x07, 0x0F, 0x02, 0x0F, 0x00)]
    assert walk == [sm.READY, sm.SWITCHED_ON, sm.ENABLED, sm.QUICK_STOP, sm.ENABLED, sm.DISABLED]
    assert not m.torque_enabled


def test_fault_needs_rising_edge_of_reset_bit():
    m = sm.DriveStateMachine()
    m.power_on()
    for cw in (0x06, 0x07, 0x0F):
        m.apply(cw)
    m.fault()
    assert m.apply(0x0F) == sm.FAULT  # FAULT REACTION ACTIVE -> FAULT, enable is ignored
    assert m.apply(0x80) == sm.DISABLED  # rising edge of bit 7
    m.fault()
    m.apply(0x80)
    assert m.apply(0x80) == sm.FAULT  # bit 7 held high is no new edge


@pytest.mark.parametrize("code,state", [(0, sm.ENABLED), (1, sm.FAULT_REACTION),
                                        (2, sm.DISABLED), (3, sm.QUICK_STOP)])
def test_abort_connection_option_codes(code, state):
    m = sm.DriveStateMachine()
    m.power_on()
    for cw in (0x06, 0x07, 0x0F):
        m.apply(cw)
    m.abort_connection(code)
    assert m.state == state


def test_allocation_is_inverted_exactly():
    alloc = Allocation(0.2)
    tau = alloc.forces(3.0, -1.5)
    back = alloc.inputs(tau)
    assert back["u1"] == pytest.approx(3.0, abs=1e-12)
    assert back["u2"] == pytest.approx(-1.5, abs=1e-12)
    # u2 acts along the normal J' = [-gamma, 1] / k of eq. (11)
    assert alloc.forces(0.0, 1.0)["x"] == pytest.approx(-0.2 / math.sqrt(1.04))


def test_axis_scaling_units():
    s = AxisScaling(rated_torque_Nm=0.032, gear_ratio=2.0, lead_m=0.02, counts_per_rev=4096,
                    velocity_factor=1.0, direction=-1)
    assert s.rated_force_N == pytest.approx(0.032 * 2.0 * 2 * math.pi / 0.02)
    assert s.force_to_permille(s.rated_force_N / 2) == (-500, False)
    assert s.force_to_permille(1e6)[1] is True  # beyond INTEGER16: clamped and reported
    assert s.counts_to_position(s.position_to_counts(0.123)) == pytest.approx(0.123, abs=s.m_per_count)
    assert s.units_to_velocity(s.velocity_to_units(-0.4)) == pytest.approx(-0.4, abs=s.m_per_count)


@pytest.fixture
def cell_and_link():
    cfg = hil_cfg()
    with master_and_cell(cfg) as (cell, link, plant):
        yield cell, link, plant, cfg


def test_bring_up_reaches_operation_enabled_with_configured_objects(cell_and_link):
    cell, link, plant, cfg = cell_and_link
    meas = link.start()
    assert {n: d.state for n, d in link.drives.items()} == {"x": "OPERATION ENABLED",
                                                            "y": "OPERATION ENABLED"}
    # What each simulated drive holds after the SDO configuration, both drives in one compare.
    configured = {name: {"0x6061": drive.get(0x6061), "0x6007": drive.get(0x6007),
                         "0x1017": drive.get(0x1017),
                         "rpdo1": [(v.index, v.subindex) for v in drive.node.rpdo[1]],
                         "tpdo": [[v.index for v in drive.node.tpdo[n]] for n in (1, 2)],
                         "rpdo1 trans_type": drive.node.rpdo[1].trans_type}
                  for name, drive in cell.drives.items()}
    expected = {"0x6061": 10,  # cyclic synchronous torque
                "0x6007": cfg["cia402"]["abort_connection_option"],
                "0x1017": cfg["cia402"]["heartbeat_ms"],
                "rpdo1": [(0x6040, 0), (0x6071, 0)],
                "tpdo": [[0x6041, 0x6077], [0x6064, 0x606C]],
                "rpdo1 trans_type": 1}
    assert configured == {"x": expected, "y": expected}
    assert cell.released and cell.k == 0  # t0 is the enabling SYNC: no step before it
    assert meas == {"q1": 0.0, "q1_dot": 0.0, "lambda": -1.0, "u2": 0.0}
    link.stop()
    assert {d.machine.state for d in cell.drives.values()} == {sm.DISABLED}


def test_constant_command_moves_the_mass_as_predicted(cell_and_link):
    cell, link, plant, cfg = cell_and_link
    link.start()
    for _ in range(500):
        meas = link.exchange({"u1": 2.0, "u2": 3.0})
    link.stop()
    # Cyclic synchronous: the torque latched at the enable SYNC (zero) acts over [t0, t1), the
    # first command from t1 on; 500 SYNCs later the mass has been pushed for 0.499 s.
    t = 0.499
    assert plant.steps[0][1]["u1"] == 0.0
    u1 = plant.steps[1][1]["u1"]  # what the drives applied after per-mille quantization
    assert u1 == pytest.approx(2.0, abs=0.01)
    assert meas["q1"] == pytest.approx(0.5 * u1 / plant.m * t * t, rel=1e-6)
    assert meas["q1_dot"] == pytest.approx(u1 / plant.m * t, rel=1e-6)
    assert meas["lambda"] == pytest.approx(3.0 - 1.0, abs=0.02)
    assert meas["u2"] == pytest.approx(3.0, abs=0.02)
    assert [s[0] for s in plant.steps[:3]] == [0.0, 0.001, 0.002]  # t_k = k dt, no drift
    assert link.events.missed_cycles == 0


def test_force_sensor_in_frame_mode_measures_lambda_every_cycle():
    # examples/cia402-two-drives.toml: the sensor sends its own frame, no CANopen node; a
    # changing u2 gives every cycle its own lambda to decode.
    cfg = hil_cfg(['cia402.sensor.mode="frame"'])
    with master_and_cell(cfg) as (cell, link, plant):
        assert link.sensor.node is None
        link.start()
        measured, truth = [], []
        for k in range(50):
            measured.append(link.exchange({"u1": 0.0, "u2": 1.0 + 0.1 * k})["lambda"])
            truth.append(plant.outputs()["lambda"])
        link.stop()
    assert link.events.missed_cycles == 0  # the frame completes each SYNC's set, as a TPDO
    assert measured == pytest.approx(truth, abs=1e-3)  # 1 mN counts
    # u2 of cycle 48 acts over the last period (cycle 49's is latched, acting from t50)
    assert truth[-1] == pytest.approx(1.0 + 4.8 - 1.0, abs=0.02)


def test_run_view_counts_syncs_once_both_drives_are_enabled():
    view = Cia402RunView(hil_cfg())
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)

    def status(node, sw):
        return can.Message(arbitration_id=0x180 + node, data=sw.to_bytes(2, "little") + b"\0\0",
                           is_extended_id=False)

    for msg in (sync, status(1, 0x0237), sync, status(2, 0x0233), sync):
        view.on_frame(msg)
    assert view.k == 0  # y only SWITCHED ON: the plant is not released yet
    for msg in (status(2, 0x0237), sync, status(1, 0x0237), status(2, 0x0237), sync, sync):
        view.on_frame(msg)
    assert view.k == 3
