"""``hil``'s view of the ``cia402`` protocol (third entry of ``bridge.config.hil_config.PROTOCOLS``).

- Progress: CANopen SYNC carries no cycle index, so the plant cycle is counted the way the
  simulated cell steps: once every drive's TPDO 1 statusword shows OPERATION ENABLED the plant
  is released, and from then on every SYNC is one plant period (fault-reset SYNCs included).
- result.csv: the DBC is not used on this path; u1, u2 of row k are what the drives applied
  over [t_k, t_k+1) (plant.csv's ``u1_applied``, ``u2_applied``: the per-mille torques through
  the allocation (11)), not the controller's unquantized command.
"""

from __future__ import annotations

import can
import numpy as np

from bridge.can.transport import is_real_bus
from bridge.config.run_config import RunConfig
from bridge.core.run_logs import merge_run_logs
from bridge.protocols.cia402.bus_load import cycle_frames, cycle_time_s
from bridge.protocols.cia402.od import SYNC_COB_ID, TPDO1_BASE
from bridge.protocols.cia402.schema import Cia402Settings
from smc_hil.errors import ConfigError

#: Statusword bits 0-3, 5, 6 and the pattern of OPERATION ENABLED (CiA 402 table 30).
STATE_MASK, ENABLED_PATTERN = 0x6F, 0x27


class Cia402RunView:
    """Cycle counter and result merging of a cia402 run (see the module doc)."""

    def __init__(self, cfg: RunConfig | dict) -> None:
        self.run = RunConfig.of(cfg)
        self.c: Cia402Settings = self.run.protocol_settings
        self.tpdo1 = {TPDO1_BASE + node_id for node_id in self.c.node_ids}
        self.enabled: dict[int, bool] = {}
        self.released = False
        self.k = 0

    def on_frame(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        if cob == SYNC_COB_ID and not msg.is_remote_frame:
            self.k += self.released
        elif cob in self.tpdo1 and not self.released and len(msg.data) >= 2:
            statusword = int.from_bytes(bytes(msg.data[:2]), "little")
            self.enabled[cob] = statusword & STATE_MASK == ENABLED_PATTERN
            self.released = len(self.enabled) == len(self.tpdo1) and all(self.enabled.values())

    def series(self, plant_rows: list[dict], ctrl_rows: list[dict],
               dt: float) -> dict[str, np.ndarray]:
        """Rows k = 0 .. the controller's last cycle: plant row k (outputs at t_k, torque
        applied over [t_k, t_k+1)) with the controller's row k; u1, u2 = the applied ones."""
        return merge_run_logs(plant_rows, ctrl_rows, dt)

    def report(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        """Why the run ended, on both sides: the master's stop reason and the drives' own."""
        master = ctrl_stats.get("cia402", {})
        return {"cia402": {
            "stop_reason": master.get("stop_reason"),
            "master_drive_states": master.get("drive_states"),
            "drive_states": plant_stats.get("drive_states"),
            "drives_ended": plant_stats.get("ended"),
            "drive_reactions": plant_stats.get("reactions", []),
        }}

    def refusal(self) -> str | None:
        """Why ``hil`` cannot run this config: it would put simulated drives on a real bus."""
        bus = self.run.bus
        if not is_real_bus(bus):
            return None
        return (f"bus: {bus.transport} {bus.channel!r} is a real bus and `hil` would put "
                "simulated drives on it; against real drives run `smc-hil controller --config "
                "FILE` (docs/deploying.md)")

    def watchdog_budget_s(self) -> float:
        """The longest CiA 402 watchdog [s]: heartbeats (drive, master) and the TPDO timeout."""
        c = self.c
        return max(c.heartbeat_timeout_s, c.master_heartbeat_timeout_ms / 1e3,
                   c.tpdo_timeout_s * c.max_missed_cycles)

    def bus_load_line(self) -> str:
        """``check-config``'s line: the CiA 402 cycle's own load (SYNC, RPDOs, TPDOs:
        :mod:`bridge.protocols.cia402.bus_load`); a realtime config whose frames (worst-case
        stuffing) do not fit one period is refused (ConfigError)."""
        bitrate, rate = self.run.bus.bitrate, self.run.timing.rate_hz
        frames = cycle_frames(self.c)
        lo, hi = (cycle_time_s(frames, bitrate, s) for s in (False, True))
        if self.run.timing.realtime and hi * rate > 1.0:
            raise ConfigError(self.run.source, "timing.rate_hz",
                              f"{rate:g} Hz: the {len(frames)} CiA 402 frames of a cycle (SYNC, "
                              f"RPDOs, TPDOs) need {lo * 1e6:.0f}-{hi * 1e6:.0f} us at {bitrate} "
                              f"bit/s, more than the {1e6 / rate:.0f} us period",
                              f"at most {1.0 / hi:.0f} Hz, or a faster bus.bitrate")
        names = ", ".join(f"{n} {b} B" for n, b in frames)
        return (f"# CiA 402 bus load of {len(frames)} frames/cycle ({names}) at {rate:g} Hz, "
                f"{bitrate} bit/s: {lo * 1e6:.0f}-{hi * 1e6:.0f} us = {lo * rate:.0%} (no stuffing) "
                f".. {hi * rate:.0%} (worst-case stuffing); heartbeats, EMCY, SDO not counted")

    def control_cycles(self, plant_stats: dict, ctrl_stats: dict) -> int:
        """The run's control cycles: the master's (the simulated cell also steps during the
        quick-stop ramp after the last control cycle)."""
        return (ctrl_stats.get("cia402") or {}).get("cycles", plant_stats.get("cycles", 0))

    def deadline_sides(self, plant_stats: dict, ctrl_stats: dict) -> tuple[dict, dict]:
        """({side: deadline misses}, {side: cycles}) of a realtime run: the master's SYNC loop
        (controller side) and the simulated drives' loop, where it reports one."""
        misses, cycles = {}, {}
        if "deadline_misses" in plant_stats:
            misses["plant"], cycles["plant"] = plant_stats["deadline_misses"], plant_stats.get("cycles", 0)
        master = ctrl_stats.get("cia402") or {}
        if "deadline_misses" in master:
            misses["controller"] = master["deadline_misses"]
            # the control cycles' deadlines only (not the SYNCs of the bring-up and shutdown walks)
            cycles["controller"] = master.get("deadlines") or master.get("cycles", 0)
        return misses, cycles

    def timing(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        """The master's SYNC timing, metrics.json ``timing.cia402_sync``, and the simulated
        cell's CPU (``timing.cia402_cell``: its loop per SYNC, its process per SYNC)."""
        master = ctrl_stats.get("cia402")
        cell = {k: plant_stats.get(k) for k in ("cell_cycle_cpu_us", "process_cpu_per_sync_us")}
        cell_timing = {"cia402_cell": cell if any(v is not None for v in cell.values()) else None}
        if not master:
            return {"cia402_sync": None, **cell_timing}
        keys = ("sync_producer", "deadline_misses", "skipped_cycles", "sync_lateness_us", "syncs",
                "late_tpdos", "missing_tpdos", "round_trip_us", "master_cycle_cpu_us",
                "sync_pacing_cpu_us", "sync_late", "miss_causes", "miss_log")
        return {"cia402_sync": {k: master.get(k) for k in keys}, **cell_timing}

    @staticmethod
    def summary(timing: dict) -> tuple[str, tuple[str, dict | None], tuple[str, dict | None]]:
        """What ``hil`` prints: the SYNC total with the state walks named apart from the control
        cycles; the master's SYNC lateness and its round trip (SYNC to the last TPDO) [us]."""
        sync = timing.get("cia402_sync") or {}
        walks = f"; {sync['syncs']} SYNCs with the state walks" if sync.get("syncs") else ""
        return walks, ("SYNC lateness", sync.get("sync_lateness_us")), \
            ("round trip (SYNC to last TPDO)", sync.get("round_trip_us"))

