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

from bridge.core.run_logs import merge_run_logs
from bridge.protocols.cia402.od import SYNC_COB_ID, TPDO1_BASE

#: Statusword bits 0-3, 5, 6 and the pattern of OPERATION ENABLED (CiA 402 table 30).
STATE_MASK, ENABLED_PATTERN = 0x6F, 0x27


class Cia402RunView:
    """Cycle counter and result merging of a cia402 run (see the module doc)."""

    def __init__(self, cfg: dict) -> None:
        drives = cfg["cia402"]["drives"]
        self.tpdo1 = {TPDO1_BASE + drives[n]["node_id"] for n in ("x", "y")}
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

