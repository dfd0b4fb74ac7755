"""Plant side of ``bus.protocol = "cia402"``: the plant FMU behind two simulated CiA 402 drives
(axes x, y) and a simulated force sensor, on the configured bus.

Started by ``smc-hil hil`` (:data:`bridge.config.hil_config.PROTOCOLS`) or by hand with the same
arguments as ``smc-hil plant``. The cell is paced by the master's SYNC frames
(:class:`bridge.protocols.cia402.sim_drive.SimCell`, whose loop runs in this process's main thread);
it serves until the master stops the nodes (NMT
pre-operational after the run), SIGTERM/SIGINT, or ``IDLE_TIMEOUT_S`` without any SYNC.
Writes ``plant.csv`` (k, t, outputs at t_k, u1_applied, u2_applied over [t_k, t_k+1), as the
smc-dbc plant does) and ``plant_stats.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from bridge.can.transport import BUS_LOST_ERRORS, open_transport
from bridge.config.hil_config import add_run_arguments, load_run
from bridge.config.run_config import RunConfig
from bridge.core.cycle_engine import DRAIN_ROWS, CycleEngine, apply_settings
from bridge.core.lifecycle import RowLog, StopFlag, percentiles_us, write_json
from bridge.plant.plant_map import make_plant
from bridge.protocols.cia402.network import close_network, open_network
from bridge.protocols.cia402.scaling import Allocation, AxisScaling, SensorScaling
from bridge.protocols.cia402.schema import Cia402Settings
from bridge.protocols.cia402.sim_drive import HEARTBEAT_POLL_S, SimCell, SimDrive, SimForceSensor
from smc_hil.paths import prepare_out_dir

#: Without any SYNC for this long after the start, the master is gone [s] (slow VMs: generous).
IDLE_TIMEOUT_S = 120.0
POLL_S = 0.05


def build_cell(network, config: RunConfig, plant, gamma: float) -> SimCell:
    """Two drives, the force sensor and the plant on ``network``, as the run's ``[cia402]``
    settings say (``config.protocol_settings``: drives, sensor, sim)."""
    c: Cia402Settings = config.protocol_settings
    drives = {n: SimDrive(network, axis.node_id, AxisScaling.from_config(axis), c.sim.rpdo_timeout_syncs)
              for n, axis in c.drives.items()}
    s = c.sensor
    sensor = SimForceSensor(network, s.node_id, SensorScaling(s.counts_per_N, s.direction),
                            None if s.mode == "tpdo" else s.frame_cob_id)
    faults = {"kind": c.sim.fault_kind, "axis": c.sim.fault_axis,
              "at_s": c.sim.fault_at_s, "emcy_code": c.sim.emcy_code}
    # The plant's own constraint line inverts the drives' Cartesian forces (the truth, not the
    # master's allocation.gamma, which may be wrong on purpose).
    return SimCell(network, plant, Allocation(gamma), drives, sensor, config.timing.period_s, faults,
                   c.sim.torque_timing)


class PlantRows:
    """plant.csv, written while the cell runs, in the loop's own thread between polls: each
    poll writes the rows of the SYNCs it handled (one, mostly) into the file's buffer, and the
    file is flushed every ``flush_rows`` rows (one write), so a cell killed mid-run leaves the
    rows of all but its last cycles. Rows are never formatted in a burst: 64 rows at once (one
    write each) held the loop about 1.5 ms every 64 SYNCs, and the SYNC that came meanwhile
    was answered that much later (``profile_cia402_cycle.py``: plant rows drain)."""

    def __init__(self, path: Path, flush_rows: int = DRAIN_ROWS) -> None:
        self.path, self.written = path, 0
        self.log: RowLog | None = None
        self.flush_rows, self._flushed = flush_rows, 0

    def drain(self, rows: list[dict], at_least: int = 1) -> None:
        if len(rows) - self.written < at_least:
            return
        log = self.log
        if log is None:
            log = self.log = RowLog(self.path, list(rows[self.written]))  # the header, flushed
            log.fh.reconfigure(line_buffering=False)  # rows: flushed by count, below
        for row in rows[self.written:]:
            log.row(row)
        self.written = len(rows)
        if self.written - self._flushed >= self.flush_rows:
            log.fh.flush()
            self._flushed = self.written

    def close(self, rows: list[dict]) -> None:
        self.drain(rows)
        if self.log is not None:
            self.log.close()


def serve(cell: SimCell, stop: StopFlag, rows: PlantRows | None = None) -> str:
    """Run the cell's loop (this thread is the only reader of the bus) until the master stops
    the nodes, is lost, or goes silent; return why serving ended."""
    started, last_syncs, last_change = False, 0, time.monotonic()
    while not stop:
        try:
            cell.poll(HEARTBEAT_POLL_S)
        except BUS_LOST_ERRORS as exc:
            return bus_lost(cell, exc)
        if rows is not None:
            rows.drain(cell.rows)
        if cell.syncs != last_syncs:
            last_syncs, last_change = cell.syncs, time.monotonic()
        if cell.master_lost():
            until = time.monotonic() + POLL_S  # let every drive react, then report them all
            while time.monotonic() < until:
                cell.poll(HEARTBEAT_POLL_S)
            return "master lost: " + "; ".join(cell.reactions)
        states = {d.node.nmt.state for d in cell.drives.values()}
        started = started or states == {"OPERATIONAL"}
        if started and "OPERATIONAL" not in states:
            return "master stopped the nodes (NMT)"
        if time.monotonic() - last_change > IDLE_TIMEOUT_S:
            return f"no SYNC for {IDLE_TIMEOUT_S} s"
    return f"signal {stop.reason}"


def bus_lost(cell: SimCell, exc: BaseException) -> str:
    """The bus is gone (the embedded server died): as on bus-off, every drive takes its
    0x6007 abort-connection reaction at once (recorded in ``cell.reactions``)."""
    for drive in cell.drives.values():
        before = drive.machine.state
        drive.abort_connection()
        cell.reactions.append(f"drive {drive.id}: bus lost: 0x6007 = {drive.get(0x6007)}, "
                              f"{before} -> {drive.machine.state}")
    return f"bus lost: {type(exc).__name__}: {' '.join(str(exc).split())}"


EPILOG = """\
configs with bus.protocol = "cia402": hil_configs/cia402-sim.toml (embedded bus); the
[cia402.sim] table injects faults (fault_kind = fault | emcy | heartbeat_loss at fault_at_s)
and says when a latched torque acts (torque_timing: cyclic_synchronous, the default, latched at
SYNC k over [t_k, t_k+1) as a CST drive; zero_delay, simulate's convention).
examples (normally started by `smc-hil hil`, which passes the embedded server's port):
  smc-hil cia402-sim --config hil_configs/cia402-sim.toml --set bus.port=PORT --out runs/c
  smc-hil cia402-sim --config my-vcan.toml --out runs/c      # on vcan0; the master on the same bus
serves until the master stops the nodes (NMT), loses the master's heartbeat (0x1016: the drives
take their 0x6007 reaction), a signal, or no SYNC for 120 s. Writes DIR/plant.csv (row k: y(t_k),
u1/u2_applied over [t_k, t_k+1)) and DIR/plant_stats.json (cycles, SYNCs, why it ended, drive
states, reactions).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    add_run_arguments(parser, "folder for plant.csv and stats", "runs/plant")


def run(args: argparse.Namespace) -> int:

    cfg, scenario = load_run(args)
    config = RunConfig.of(cfg)
    out = prepare_out_dir(args.out)
    stop = StopFlag()
    with make_plant(scenario) as plant:
        transport = open_transport(config.bus)  # kept: its bus lives as long as it does
        network = open_network(transport.bus, notifier=False)
        cell, engine, realtime = None, None, []
        try:
            cell = build_cell(network, config, plant, scenario.fmu_params()["gamma"])
            if config.timing.realtime:
                engine = _realtime(config, cell, realtime)
            cpu0 = time.process_time()
            why = serve(cell, stop, rows := PlantRows(out / "plant.csv"))
            cpu_s = time.process_time() - cpu0  # every thread: the loop and canopen's heartbeats
        finally:
            if engine is not None:
                engine.stop()
            if cell is not None:
                cell.close()
            close_network(network)
            transport.closed = True  # its bus was shut down with the network
        rows.close(cell.rows + [r for r in (cell.final_row(),) if r is not None])
    write_json(out / "plant_stats.json", {
        "cycles": cell.k, "syncs": cell.syncs, "ended": why,
        "sync_gaps": cell.sync_gaps, "tpdos_withheld": cell.withheld, "realtime": realtime,
        "drive_states": {n: d.machine.state for n, d in cell.drives.items()},
        "reactions": cell.reactions,
        "cell_cycle_cpu_us": percentiles_us(cell.cycle_cpu_ns),
        "process_cpu_per_sync_us": round(cpu_s / cell.syncs * 1e6, 1) if cell.syncs else None})
    return 0


def _realtime(config: RunConfig, cell: SimCell, record: list) -> CycleEngine:
    """Realtime: the process's settings from ``[timing]`` (SCHED_FIFO, mlockall, affinity; each
    falls back with an entry in ``record``) and the cycle engine's collector policy: frozen
    after set-up, off in the loop, the young generation collected once a SYNC is answered."""
    apply_settings(config.timing.realtime_settings(),
                   lambda kind, **data: record.append({"event": kind, **data}))
    engine = config.timing.cycle_engine(1)  # paced by SYNC: only the collector policy
    engine.start()
    cell.slack = engine.slack
    return engine


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.protocols.cia402.sim_process")
    add_arguments(parser)
    return run(parser.parse_args())


if __name__ == "__main__":
    raise SystemExit(main())
