"""CiA 402 cyclic exchange: raw PDO codecs, the SYNC counter (0x1019), the TPDO arrival window
and its accounting (a late TPDO is counted and never used as the next cycle's), one handler
per COB-ID. In-process virtual bus, the MassOnLine test double as the plant."""

from __future__ import annotations

import time

import can
import pytest
from cia402_helpers import MassOnLine, hil_cfg, master_and_cell, run_link, sim_cell

from bridge.can.bus_config import BusConfig
from bridge.can.transport import Transport, open_transport
from bridge.config.run_config import RunConfig
from bridge.core.link import PlantFinished
from bridge.protocols.cia402 import link as link_module
from bridge.protocols.cia402 import master
from bridge.protocols.cia402.link import Cia402PlantLink
from bridge.protocols.cia402.network import close_network, open_network
from bridge.protocols.cia402.pdo import next_sync_counter, sync_counter_of, sync_payload
from bridge.protocols.cia402.sim_drive import SimCell
from bridge.protocols.cia402.sim_process import build_cell

TPDO1_X = 0x181  # drive x's TPDO 1: statusword 0x6041, torque actual 0x6077


class HoldOneFrame:
    """The master's bus, except that once ``armed``, the next frame of ``cob_id`` is delivered
    late: only after the following frame of that COB-ID (as to a loop that read it after it had
    sent the next SYNC). Its time stamp stays the one the bus gave it."""

    def __init__(self, bus: can.BusABC, cob_id: int) -> None:
        self.bus, self.cob_id = bus, cob_id
        self.armed = False
        self.held: can.Message | None = None
        self.late: list[can.Message] = []

    def __getattr__(self, name):
        return getattr(self.bus, name)

    def recv(self, timeout=None):
        if self.late:
            return self.late.pop()
        msg = self.bus.recv(timeout)
        if msg is None or msg.arbitration_id != self.cob_id:
            return msg
        if self.armed:
            self.armed, self.held = False, msg
            return None
        if self.held is not None:
            self.late.append(self.held)  # right after the next cycle's own frame
            self.held = None
        return msg


def _ramp(k: int) -> dict[str, float]:
    # every cycle its own torques: 0.2 N steps of u1 are 20 per mille of drive x
    return {"u1": 0.5 + 0.2 * k, "u2": 1.0 - 0.1 * k}


def test_a_tpdo_delivered_after_the_next_sync_is_rejected_and_counted():
    # Drive x's TPDO 1 of cycle 10 reaches the master only after the next SYNC went out; it
    # must not pass for cycle 11's (it holds the torque applied one step earlier).
    cfg = hil_cfg(["cia402.tpdo_timeout_s=0.3"])
    proxies = []
    hold = lambda bus: proxies.append(HoldOneFrame(bus, TPDO1_X)) or proxies[0]
    with master_and_cell(cfg, master_bus=hold) as (cell, link, plant):
        link.start()
        measured, applied = [], []
        for k in range(20):
            proxies[0].armed = k == 10
            meas = link.exchange(_ramp(k))
            measured.append(None if meas is None else meas["u2"])
            applied.append(plant.steps[-1][1]["u2"])
        link.stop()
    lost = [k for k, m in enumerate(measured) if m is None]
    assert lost == [10]
    # every other cycle measures the torque applied over the step that just ended
    assert [m for m in measured if m is not None] == \
        pytest.approx([a for k, a in enumerate(applied) if k != 10], abs=1e-9)
    assert link.cyclic.stats.late_tpdos == 1
    assert link.events.missed_cycles == 1


def test_force_sensor_frame_has_one_handler_whatever_the_subscription_order():
    # Frame mode: the sensor's frame completes the cycle and carries lambda; the result must
    # not depend on the order in which handlers were registered for its COB-ID.
    cfg = hil_cfg(['cia402.sensor.mode="frame"'])
    cob = cfg["cia402"]["sensor"]["frame_cob_id"]
    results = []
    for order in (list, lambda handlers: list(reversed(handlers))):
        with master_and_cell(cfg) as (cell, link, plant):
            link.start()
            subscribers = link.network.subscribers
            for can_id in subscribers:
                subscribers[can_id] = order(subscribers[can_id])
            consumers = len(subscribers.get(cob, [])) + (cob in link.cyclic.expected)
            measured, truth = [], []
            for k in range(30):
                measured.append(link.exchange(_ramp(k))["lambda"])
                truth.append(plant.outputs()["lambda"])
            link.stop()
        assert consumers == 1  # one handler decodes the frame and marks it arrived
        assert measured == pytest.approx(truth, abs=1e-3)
        results.append(measured)
    assert results[0] == results[1]


def test_pdo_codecs_pack_as_canopen_encodes_the_configured_maps():
    cfg = hil_cfg()
    with master_and_cell(cfg) as (cell, link, plant):
        link.configure()
        drive = link.drives["x"]
        pdo_map = drive.node.rpdo[1]
        for index, value in ((0x6040, 0x000F), (0x6071, -1234)):
            pdo_map[f"{drive.node.object_dictionary[index].name}"].raw = value
        assert drive.rpdo_frame(0x000F, -1234) == bytes(pdo_map.data)
        tpdo2 = drive.tpdos[1]
        assert tpdo2.cob_id == 0x281 and tpdo2.indices == (0x6064, 0x606C)
        assert tpdo2.unpack((-5).to_bytes(4, "little", signed=True) + (7).to_bytes(4, "little")) \
            == (-5, 7)
        link.stop()


def test_sync_counter_counts_one_to_the_overflow_value_and_around():
    counters, c = [], 0
    for _ in range(5):
        c = next_sync_counter(c, 3)
        counters.append(sync_counter_of(sync_payload(c)))
    assert counters == [1, 2, 3, 1, 2]
    assert sync_payload(next_sync_counter(0, 0)) == b""  # 0x1019 = 0: SYNC without data


def test_nodes_get_the_sync_objects_and_every_cycle_is_accounted():
    cfg = hil_cfg(["cia402.sync_counter_overflow=7"])
    stats, cell, plant, served = run_link(cfg, cycles=50)
    assert served == 50 and stats["stop_reason"] is None
    assert {n: d.get(0x1019) for n, d in cell.drives.items()} == {"x": 7, "y": 7}
    assert cell.sync_gaps == 0 and cell.withheld == 0
    # every SYNC of the run answered in its window: none late, none missing
    assert (stats["late_tpdos"], stats["missing_tpdos"], stats["missed_cycles"]) == (0, 0, 0)
    assert stats["syncs"] == cell.syncs


class ScriptedBus:
    """A bus that delivers a fixed list of frames, then nothing; records what is sent."""

    def __init__(self, frames) -> None:
        self.frames, self.sent = list(frames), []

    def recv(self, timeout=None):
        return self.frames.pop(0) if self.frames else None

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def shutdown(self):
        pass


def test_the_simulated_cell_answers_only_the_newest_sync_and_counts_a_counter_gap():
    # Three SYNCs found waiting at once (counters 1, 2, then 4: SYNC 3 was lost): the plant
    # steps for each, only the last is answered (an answer to 1 or 2 would pass for a later
    # SYNC's), and the jump from 2 to 4 is a gap.
    cfg = hil_cfg()
    syncs = [can.Message(arbitration_id=0x80, data=bytes([c]), is_extended_id=False)
             for c in (1, 2, 4)]
    network = open_network(ScriptedBus(syncs), notifier=False)
    cell = build_cell(network, RunConfig.of(cfg), MassOnLine(), 0.2)
    for drive in cell.drives.values():
        drive.put(0x1019, 240)
        drive.take_sync_objects()  # as at the NMT start
    cell.poll(0.0)
    network.bus = None  # nothing to shut down
    close_network(network)
    assert (cell.syncs, cell.withheld, cell.sync_gaps) == (3, 2, 1)


def _serve_recording(cfg, cycles, monkeypatch, master_bus=None):
    """Sim cell + Cia402PlantLink as the controller process drives them; returns (stats,
    cell, {k: measured q1}). ``master_bus(channel)`` builds the master's bus instead of the
    config's (a test's proxy)."""
    if master_bus is not None:
        channel = cfg["bus"]["channel"]
        monkeypatch.setattr(link_module, "open_transport",
                            lambda bus: Transport(master_bus(channel), "virtual", channel))
    sim_transport = open_transport(BusConfig.from_table(cfg["bus"]))  # kept: its bus lives as long as it does
    sim_net = open_network(sim_transport.bus, notifier=False)
    cell = sim_cell(sim_net, cfg, MassOnLine(gamma=cfg["cia402"]["allocation"]["gamma"]))
    link = link_module.Cia402PlantLink(cfg, ("q1", "q1_dot", "lambda", "u2"), ("u1", "u2"))
    link.n_cycles = cycles
    measured = {}
    link.open()
    try:
        while True:
            try:
                cycle = link.wait_cycle(5.0)
            except PlantFinished:
                break
            if cycle is not None:
                measured[cycle.k] = cycle.meas["q1"]
                link.send_command(cycle.k, _ramp(cycle.k % 10))
    finally:
        link.close()
        stats = link.stats()["cia402"]
        cell.close()
        close_network(sim_net)
        sim_transport.closed = True
    return stats, cell, measured


def _plant_q1(cell, measured):
    """The plant's own q1 at t_k of every k the master measured (plant.csv's rows)."""
    rows = {int(r["k"]): r["q1"] for r in cell.rows}
    return {k: rows.get(k) for k in measured}


def test_bcm_sync_producer_every_cycle_is_the_plant_period_it_says(monkeypatch):
    # The kernel's broadcast manager stands in as python-can's periodic task on the virtual
    # bus, whose frames come back to the master as the BCM's do to a socketcan raw socket.
    # Whatever SYNCs the loop passes over (counted), the measurement of cycle k is the plant's
    # state at t_k.
    # One process runs master, cell and sender (whose thread catches up in bursts after a
    # stall): supervision is loosened, a GIL stall must not pass for a lost master.
    cfg = hil_cfg(["timing.mode=\"realtime\"", "timing.rate_hz=500.0",
                   "cia402.sim.rpdo_timeout_syncs=1000", "cia402.max_missed_cycles=1000"])
    cfg["cia402"]["sync_producer"] = "bcm"  # schema: socketcan only; the logic is the same
    own_echo = lambda channel: can.Bus(interface="virtual", channel=channel,
                                       receive_own_messages=True)
    stats, cell, measured = _serve_recording(cfg, 150, monkeypatch, own_echo)
    assert stats["stop_reason"] is None and stats["sync_producer"] == "bcm"
    assert len(measured) + stats["deadline_misses"] + stats["missed_cycles"] >= 150
    assert measured == pytest.approx(_plant_q1(cell, measured), abs=1e-7)  # 20-bit counts
    assert stats["syncs"] <= cell.syncs  # every SYNC the loop saw was one the cell stepped on
    assert stats["sync_lateness_us"]["p50_us"] is not None  # the BCM's phase is recorded


class DropFrames:
    """The master's bus, except that the listed frames of one COB-ID (1 = its first after
    ``armed``) never arrive."""

    def __init__(self, bus, cob_id, drop) -> None:
        self.bus, self.cob_id, self.drop = bus, cob_id, set(drop)
        self.seen = 0
        self.armed = False

    def __getattr__(self, name):
        return getattr(self.bus, name)

    def recv(self, timeout=None):
        msg = self.bus.recv(timeout)
        if self.armed and msg is not None and msg.arbitration_id == self.cob_id:
            self.seen += 1
            if self.seen in self.drop:
                return None
        return msg


def test_lost_cycles_are_counted_and_k_stays_the_plants_time(monkeypatch):
    # Drive x's position TPDO never arrives in 3 cycles (two in a row): those cycles are lost
    # and counted, and every cycle that is measured is the plant's state at its own t_k.
    cfg = hil_cfg(["cia402.tpdo_timeout_s=0.2"])
    proxies = []

    def dropping(channel):
        proxies.append(DropFrames(can.Bus(interface="virtual", channel=channel), 0x281,
                                  drop=(20, 21, 40)))
        return proxies[-1]

    original = master.Cia402Link.start
    monkeypatch.setattr(master.Cia402Link, "start",
                        lambda self: (original(self), setattr(proxies[0], "armed", True))[0])
    stats, cell, measured = _serve_recording(cfg, 60, monkeypatch, dropping)
    assert stats["stop_reason"] is None
    assert sorted(set(range(60)) - set(measured)) == [20, 21, 40]
    assert (stats["missed_cycles"], stats["missing_tpdos"]) == (3, 3)
    assert measured == pytest.approx(_plant_q1(cell, measured), abs=1e-7)


@pytest.mark.vcan
def test_bcm_sync_producer_over_vcan(vcan_channel, monkeypatch):
    # The real thing: the kernel's broadcast manager sends SYNC on vcan, the master's raw socket
    # gets it back by CAN loopback. Slow VM (TCG, Python ~25x slower: the simulated cell needs
    # more than 10 ms to answer a SYNC there): 10 Hz, generous heartbeat and RPDO supervision.
    cfg = hil_cfg(["timing.mode=\"realtime\"", "timing.rate_hz=10.0", "cia402.tpdo_window_s=0.09",
                   'cia402.sync_producer="bcm"', "cia402.heartbeat_timeout_s=60",
                   "cia402.master_heartbeat_timeout_ms=60000", "cia402.sim.rpdo_timeout_syncs=1000"],
                  transport=("socketcan", vcan_channel))
    stats, cell, measured = _serve_recording(cfg, 30, monkeypatch)
    assert stats["stop_reason"] is None and stats["sync_producer"] == "bcm"
    assert measured == pytest.approx(_plant_q1(cell, measured), abs=1e-7)
    assert stats["syncs"] <= cell.syncs


def test_each_missed_sync_deadline_is_put_down_to_its_cause(monkeypatch):
    # Realtime at 200 Hz: once the cell stalls 3 periods before it answers (the master waits
    # for the TPDOs past the next deadline: "tpdos"), once the master's own RPDO step stalls
    # 3 periods ("cycle"). Whatever else a loaded machine adds, each injected stall is counted
    # under its own cause (issue 21 item 5: which deadline a run missed, and why).

    cfg = hil_cfg(["timing.mode=\"realtime\"", "timing.rate_hz=200.0", "timing.realtime_priority=0",
                   "cia402.tpdo_window_s=0.1", "cia402.sim.rpdo_timeout_syncs=1000",
                   "cia402.max_missed_cycles=1000"])
    stall_s = 3 / 200
    step, command = SimCell._step, master.Cia402Link.command
    commands = []

    def stalling_step(self, torque):
        if self.released and self.k == 20:
            time.sleep(stall_s)
        step(self, torque)

    def stalling_command(self, cmd):
        commands.append(1)
        if len(commands) == 40:
            time.sleep(stall_s)
        command(self, cmd)

    monkeypatch.setattr(SimCell, "_step", stalling_step)
    monkeypatch.setattr(master.Cia402Link, "command", stalling_command)
    stats, _cell, _measured = _serve_recording(cfg, 60, monkeypatch)
    causes = stats["miss_causes"]
    assert set(causes) == {"tpdos", "cycle", "wake-up"}
    assert causes["tpdos"] >= 1 and causes["cycle"] >= 1
    assert sum(causes.values()) == stats["deadline_misses"]
    # each miss one by one (a SYNC late by whole periods is one record of several misses),
    # where its time went: the cell's stall in the answer, the master's in its own work (lower
    # bounds: each stall slept at least stall_s)
    log = stats["miss_log"]
    assert 2 <= len(log) <= min(sum(causes.values()), link_module.MISS_LOG_MAX)
    assert any(m["cause"] == "tpdos" and m["answer_us"] >= stall_s * 1e6 for m in log)
    assert any(m["cause"] == "cycle" and m["work_us"] >= stall_s * 1e6 for m in log)


def test_tpdos_read_before_the_next_sync_still_measure_each_cycle_at_its_t_k(monkeypatch):
    # cia402.tpdo_read = "before_sync": the SYNC of cycle k+1 goes out with u_k's RPDOs at the
    # end of send_command, its TPDOs are read spin_s before the deadline after it. Whatever
    # the SYNCs skipped on a loaded machine, the measurement of cycle k is the plant at t_k,
    # and the round trip (bus stamps) stays within the period.
    cfg = hil_cfg(["timing.mode=\"realtime\"", "timing.rate_hz=200.0", "timing.realtime_priority=0",
                   "cia402.tpdo_read=\"before_sync\"", "cia402.sim.rpdo_timeout_syncs=1000",
                   "cia402.max_missed_cycles=1000"])
    reads = []
    read_point = Cia402PlantLink._wait_read_point
    monkeypatch.setattr(Cia402PlantLink, "_wait_read_point",
                        lambda self: reads.append(1) or read_point(self))
    stats, cell, measured = _serve_recording(cfg, 100, monkeypatch)
    assert stats["stop_reason"] is None
    assert len(reads) >= len(measured) - 1 - stats["missed_cycles"]  # all but cycle 0's, lost ones
    assert len(measured) + stats["deadline_misses"] + stats["missed_cycles"] >= 100
    assert measured == pytest.approx(_plant_q1(cell, measured), abs=1e-7)  # 20-bit counts
    assert 0 < stats["round_trip_us"]["p50_us"] < 1e6 / 200
    assert stats["master_cycle_cpu_us"]["p50_us"] is not None
