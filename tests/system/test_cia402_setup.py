"""CiA 402 set-up and cycle contract (issue 20, item 4): the CiA 301 write order of the SYNC
objects, SDO aborts as one line naming drive, object and abort code, 0x6076 checked, the torque
latched at SYNC k acting over [t_k, t_k+1), a normal stop that ramps, every node's heartbeat
watched, a TPDO answered after the next SYNC, the cycle's own bus load, and the standalone
controller's exit status. Simulated cell and master in process (virtual bus) unless a test
needs the real command line (then the cell is in process behind an in-process embedded hub and
``smc-hil controller`` is a child process)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from contextlib import contextmanager

import can
import canopen
import pytest
from can_hub_helpers import running_hub
from canopen.sdo import SdoAbortedError
from cia402_helpers import SIM_CONFIG, MassOnLine, hil_cfg, master_and_cell, new_channel, sim_cell

from bridge.can.bus_config import BusConfig
from bridge.can.transport import open_transport
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from bridge.core.link import PlantFinished
from bridge.core.outcome import Deadlines
from bridge.protocols.cia402 import link as link_module
from bridge.protocols.cia402 import od as odefs
from bridge.protocols.cia402 import state402 as sm
from bridge.protocols.cia402.link import Cia402PlantLink
from bridge.protocols.cia402.master import Cia402Link
from bridge.protocols.cia402.network import close_network, open_network
from bridge.protocols.cia402.scaling import Allocation
from smc_hil.cli import main

TPDO1_X = 0x181
CONTROLLER_TIMEOUT_S = 240  # a child process on a loaded 2-core machine


def _forces(cfg, plant, start=0):
    """Axis forces [N] of every plant step from ``start`` on (what the drives applied)."""
    alloc = Allocation(cfg["cia402"]["allocation"]["gamma"])
    return [alloc.forces(inputs["u1"], inputs["u2"]) for _, inputs in plant.steps[start:]]


# -- CiA 301 write order -------------------------------------------------------------------------
def test_the_simulated_drive_refuses_0x1019_while_0x1006_is_set():
    # The test drive enforces the rule (else the order test below could not fail).
    cfg = hil_cfg()
    channel = cfg["bus"]["channel"]
    sim_net = open_network(can.Bus(interface="virtual", channel=channel), notifier=False)
    master_net = open_network(can.Bus(interface="virtual", channel=channel))
    cell = sim_cell(sim_net, cfg, MassOnLine())
    try:
        node = canopen.RemoteNode(1, odefs.drive_od(1))
        master_net.add_node(node)
        node.sdo[0x1006].raw = 1000
        with pytest.raises(SdoAbortedError) as info:
            node.sdo[0x1019].raw = 240
        assert info.value.code == 0x08000022
        node.sdo[0x1006].raw = 0
        node.sdo[0x1019].raw = 240  # allowed while 0x1006 = 0
        assert cell.drives["x"].get(0x1019) == 240
    finally:
        cell.close()
        close_network(master_net)
        close_network(sim_net)


def test_sync_objects_are_written_in_the_cia301_order_and_the_drives_take_them():
    cfg = hil_cfg()
    with master_and_cell(cfg, period_s=0.001) as (cell, link, plant):
        written = []
        for drive in (*cell.drives.values(), cell.sensor):
            drive.node.add_write_callback(
                lambda index, subindex, od, data, who=drive.id: index in (0x1006, 0x1007, 0x1019)
                and written.append((who, index, od.decode_raw(data))))
        link.start()
        link.stop()
    for node_id in (1, 2, 3):
        assert [(i, v) for who, i, v in written if who == node_id] == \
            [(0x1006, 0), (0x1019, 240), (0x1007, 0), (0x1006, 1000)]
    assert cell.drives["x"].sync_overflow == 240


# -- SDO aborts and 0x6076 through the command line ----------------------------------------------
@contextmanager
def cell_behind_a_hub(cell_overrides=()):
    """The simulated cell on an in-process embedded hub; yields (cell, port)."""
    with running_hub() as hub:
        cfg = load_hil_config(SIM_CONFIG, ["bus.embedded_server=hub", f"bus.port={hub.port}",
                                           *cell_overrides])
        transport = open_transport(BusConfig.from_table(cfg["bus"]))
        network = open_network(transport.bus, notifier=False)
        cell = sim_cell(network, cfg, MassOnLine(gamma=cfg["cia402"]["allocation"]["gamma"]))
        try:
            yield cell, hub.port
        finally:
            cell.close()
            close_network(network)
            transport.closed = True


def _controller(port, out, *sets, duration_s=0.2):
    args = [sys.executable, "-m", "smc_hil.cli", "controller", "--config", str(SIM_CONFIG),
            "--set", "bus.embedded_server=hub", "--set", f"bus.port={port}",
            "--duration", str(duration_s), "--out", str(out)]
    for item in sets:
        args += ["--set", item]
    return subprocess.run(args, capture_output=True, text=True, timeout=CONTROLLER_TIMEOUT_S)


def test_an_sdo_abort_in_set_up_is_one_line_naming_drive_object_and_abort_code(tmp_path):
    with cell_behind_a_hub() as (cell, port):
        def refuse(index, subindex, od, data):
            if index == 0x6085:
                raise SdoAbortedError(0x06090030)
        cell.drives["x"].node.add_write_callback(refuse)
        proc = _controller(port, tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines == [
        f"smc-hil: {SIM_CONFIG}: drive x (node 1): SDO write of 0x6085:00 (Quick stop "
        "deceleration) = 20000 refused: abort 0x06090030 (Value range of parameter exceeded)"]
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    assert stats["stop_reason"] == "set-up refused: " + lines[0].split(f"{SIM_CONFIG}: ")[1]
    # no TPDO ever came: no state is reported for the drives
    assert stats["cia402"]["drive_states"] == {"x": None, "y": None}


def test_a_rated_torque_mismatch_is_one_line_before_any_torque(tmp_path):
    # The drive's motor has 64 mN m, the config says 0.032 N m: every force would double.
    with cell_behind_a_hub(["cia402.drives.x.rated_torque_Nm=0.064"]) as (cell, port):
        proc = _controller(port, tmp_path)
        assert cell.syncs == 0 and cell.k == 0  # refused before the first SYNC
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"smc-hil: {SIM_CONFIG}: cia402.drives.x.rated_torque_Nm: value 0.032 N m, but drive x "
        "(node 1) has 0x6076 (motor rated torque) = 64 mN m: every torque would be off by 2x "
        "(allowed: 0.064, or cia402.drives.x.write_rated_torque = true where the drive takes "
        "0x6076)"]


def test_the_rated_torque_is_written_where_the_config_asks():
    master_cfg = hil_cfg(["cia402.drives.x.write_rated_torque=true"])
    cell_cfg = load_hil_config(SIM_CONFIG, ["bus.transport=virtual",
                                            f"bus.channel={master_cfg['bus']['channel']}",
                                            "cia402.drives.x.rated_torque_Nm=0.064"])
    channel = master_cfg["bus"]["channel"]
    sim_net = open_network(can.Bus(interface="virtual", channel=channel), notifier=False)
    master_net = open_network(can.Bus(interface="virtual", channel=channel))
    plant = MassOnLine()
    cell = sim_cell(sim_net, cell_cfg, plant)
    link = Cia402Link(master_net, RunConfig.of(master_cfg).protocol_settings)
    try:
        assert cell.drives["x"].get(0x6076) == 64
        link.start()
        for _ in range(3):
            link.exchange({"u1": 2.0, "u2": 0.0})
        link.stop()
    finally:
        link.stop_heartbeat()
        cell.close()
        close_network(master_net)
        close_network(sim_net)
    assert cell.drives["x"].get(0x6076) == 32
    assert plant.steps[1][1]["u1"] == pytest.approx(2.0, abs=0.02)  # not 4 N


# -- when the torque acts --------------------------------------------------------------------------
@pytest.mark.parametrize("timing,delay", [("cyclic_synchronous", 1), ("zero_delay", 0)])
def test_the_torque_latched_at_sync_k_acts_over_the_next_period(timing, delay):
    cfg = hil_cfg([f'cia402.sim.torque_timing="{timing}"'])
    sent = [0.5 + 0.1 * k for k in range(20)]  # every cycle its own u1
    with master_and_cell(cfg) as (cell, link, plant):
        link.start()
        for k, u1 in enumerate(sent):
            link.exchange({"u1": u1, "u2": 0.0})
        n = len(plant.steps)
        link.stop()
    applied = [inputs["u1"] for _, inputs in plant.steps[:n]]
    # u_k (computed from y(t_k), sent before SYNC k+1) acts over [t_k+delay, t_k+delay+1)
    assert applied[delay:] == pytest.approx(sent[:n - delay], abs=0.011)  # 0.01 N per mille
    assert applied[:delay] == [0.0] * delay


# -- normal stop ------------------------------------------------------------------------------------
def test_a_normal_stop_ramps_the_torque_down_before_disable_voltage():
    cfg = hil_cfg()
    with master_and_cell(cfg) as (cell, link, plant):
        seen = []
        machine = cell.drives["y"].machine
        apply = machine.apply
        machine.apply = lambda cw: seen.append((machine.state, cw)) or apply(cw)
        link.start()
        for _ in range(50):
            link.exchange({"u1": 2.0, "u2": 3.0})
        n = len(plant.steps)
        link.stop()
        final = {a: d.machine.state for a, d in cell.drives.items()}
    assert (sm.ENABLED, 0x0000) not in seen  # never "disable voltage" from OPERATION ENABLED
    assert (sm.ENABLED, 0x0002) in seen      # quick stop first
    y = [abs(f["y"]) for f in _forces(cfg, plant, n)]
    rated = cell.drives["y"].scaling.rated_force_N
    step = cfg["cia402"]["quick_stop_deceleration"] / 1000 * 1e-3 * rated  # 20 per mille a step
    ramp = [v for v in y if v > 0]
    assert len(ramp) >= 10 and y[len(ramp):] == [0.0] * (len(y) - len(ramp))
    assert all(0 <= a - b <= step + rated / 1000 for a, b in zip(ramp, ramp[1:]))
    assert final == {"x": sm.DISABLED, "y": sm.DISABLED}


# -- heartbeat of every node -----------------------------------------------------------------------
def test_the_force_sensor_gets_0x1017_and_its_heartbeat_is_watched():
    cfg = hil_cfg(["cia402.heartbeat_ms=20", "cia402.heartbeat_timeout_s=0.3"])
    sim_net = open_network(can.Bus(interface="virtual", channel=cfg["bus"]["channel"]),
                           notifier=False)
    cell = sim_cell(sim_net, cfg, MassOnLine())
    link = Cia402PlantLink(cfg, ("q1", "q1_dot", "lambda", "u2"), ("u1", "u2"))
    link.n_cycles = 10**6
    link.open()
    silenced = None
    try:
        while True:
            try:
                cycle = link.wait_cycle(5.0)
            except PlantFinished:
                break
            if cycle.k == 20:
                cell.sensor.node.nmt.stop_heartbeat()
                silenced = time.monotonic()
            link.send_command(cycle.k, {"u1": 0.0, "u2": 1.0})
            time.sleep(0.001)
    finally:
        link.close()
        cell.close()
        close_network(sim_net)
    stats = link.stats()["cia402"]
    assert cell.sensor.get(0x1017) == 20
    assert stats["stop_reason"].startswith("force sensor: no heartbeat for ")
    assert time.monotonic() - silenced < 5.0
    assert stats["heartbeat_lost"] == [stats["stop_reason"]]


# -- a TPDO answered after the next SYNC -----------------------------------------------------------
class AnswerAfterNextSync:
    """The master's bus, except that once ``armed`` the next frame of ``cob_id`` is withheld
    and delivered only after the master's next SYNC, stamped then: as a drive that answered
    SYNC k after SYNC k+1 was on the bus, just before its answer to SYNC k+1."""

    def __init__(self, bus: can.BusABC, cob_id: int) -> None:
        self.bus, self.cob_id = bus, cob_id
        self.armed = False
        self.held: can.Message | None = None
        self.release = False

    def __getattr__(self, name):
        return getattr(self.bus, name)

    def send(self, msg, timeout=None):
        self.bus.send(msg, timeout)
        if msg.arbitration_id == 0x080 and self.held is not None:
            self.release = True

    def recv(self, timeout=None):
        if self.release:
            msg, self.held, self.release = self.held, None, False
            msg.timestamp = time.time()
            return msg
        msg = self.bus.recv(timeout)
        if self.armed and msg is not None and msg.arbitration_id == self.cob_id:
            self.armed, self.held = False, msg
            return None
        return msg


def test_a_tpdo_answered_after_the_next_sync_is_late_and_not_the_next_measurement():
    cfg = hil_cfg(["cia402.tpdo_timeout_s=0.3"])
    proxies = []
    wrap = lambda bus: proxies.append(AnswerAfterNextSync(bus, TPDO1_X)) or proxies[0]
    with master_and_cell(cfg, master_bus=wrap) as (cell, link, plant):
        link.start()
        measured, applied = [], []
        for k in range(20):
            proxies[0].armed = k == 10
            meas = link.exchange({"u1": 0.5 + 0.2 * k, "u2": 1.0 - 0.1 * k})
            measured.append(None if meas is None else meas["u2"])
            applied.append(plant.steps[-1][1]["u2"])
        link.stop()
    assert [k for k, m in enumerate(measured) if m is None] == [10]
    # cycle 11 measures its own torque (0x6077 of the step that just ended), not cycle 10's
    assert [m for m in measured if m is not None] == \
        pytest.approx([a for k, a in enumerate(applied) if k != 10], abs=1e-9)
    assert link.cyclic.stats.late_tpdos == 1
    assert link.events.missed_cycles == 1


# -- the cycle's own bus load -----------------------------------------------------------------------
def test_check_config_computes_the_cia402_cycle_and_refuses_one_that_cannot_fit(capsys):
    assert main(["check-config", str(SIM_CONFIG)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    # SYNC 1 B (counter), 2 x RPDO 4 B, 2 x TPDO1 4 B, 2 x TPDO2 8 B, sensor TPDO 4 B at 1 Mbit/s:
    # 336 + 5 x 79 + 2 x 111 ... worst-case stuffing 65 + 5 x 95 + 2 x 135 = 810 bits
    assert "8 frames/cycle" in last and "672-810 us = 67% (no stuffing) .. 81%" in last
    status = main(["check-config", str(SIM_CONFIG), "--set", "timing.mode=realtime",
                   "--set", "timing.rate_hz=2000", "--set", "bus.bitrate=500000"])
    assert status == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"smc-hil: {SIM_CONFIG}: timing.rate_hz: 2000 Hz: the 8 CiA 402 frames of a cycle (SYNC, "
        "RPDOs, TPDOs) need 1344-1620 us at 500000 bit/s, more than the 500 us period (allowed: "
        "at most 617 Hz, or a faster bus.bitrate)"]


# -- the standalone controller's exit status --------------------------------------------------------
def _standalone_controller(tmp_path, monkeypatch, deadlines=None):
    """`smc-hil controller` in process against the simulated cell (MassOnLine: the goals of the
    cartesian scenario are not met), optionally with the master's deadline count replaced."""
    if deadlines is not None:
        monkeypatch.setattr(link_module.Cia402PlantLink, "deadlines", lambda self: deadlines)
    channel = new_channel()
    cfg = hil_cfg(transport=("virtual", channel))
    sim_net = open_network(can.Bus(interface="virtual", channel=channel), notifier=False)
    cell = sim_cell(sim_net, cfg, MassOnLine())
    try:
        return main(["controller", "--config", str(SIM_CONFIG), "--set", "bus.transport=virtual",
                     "--set", f"bus.channel={channel}", "--duration", "0.6", "--out",
                     str(tmp_path)])
    finally:
        cell.close()
        close_network(sim_net)


def test_standalone_controller_exits_as_hil_on_missed_deadlines(tmp_path, monkeypatch, capsys):
    status = _standalone_controller(tmp_path, monkeypatch,
                                    [Deadlines("controller (SYNC)", 48, 600)])  # 8 %
    assert status == 5
    assert "smc-hil: controller: missed deadlines: controller (SYNC): 48 of 600 cycles missed " \
        "their deadline" in capsys.readouterr().err


def test_standalone_controller_exits_as_hil_when_the_goals_are_not_met(tmp_path, monkeypatch,
                                                                      capsys):
    assert _standalone_controller(tmp_path, monkeypatch) == 6
    assert "smc-hil: controller: did not converge: " in capsys.readouterr().err
