"""Moved from bridge.hil.run (issue 16 layout)."""

from __future__ import annotations

import can
import numpy as np

from bridge.can import codec as cc
from bridge.core.cycle import unwrap_next
from bridge.core.run_logs import merge_run_logs


class DbcRunView:
    """smc-dbc: the cycle index k is unwrapped (:mod:`bridge.core.cycle`) from the E2E counter
    of the measurement PDU's head frame (no SYNC); u_k is what the plant applied (realtime: ``cmd_k`` in
    plant.csv says which command that was)."""

    def __init__(self, cfg: dict) -> None:
        self.codec = cc.Codec(cfg["_dbc_path"], fd=cfg["bus"]["fd"])
        self.head = self.codec.frame(self.codec.measurement_pdu)
        self.k = 0

    def on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id == self.head.frame_id and len(msg.data) == self.head.length:
            # the first cycle not before the latest seen (the bus shows a PDU more than once)
            self.k = unwrap_next(self.codec.counter_of(msg), self.k - 1)

    def series(self, plant_rows: list[dict], ctrl_rows: list[dict],
               dt: float) -> dict[str, np.ndarray]:
        return merge_run_logs(plant_rows, ctrl_rows, dt)

    def report(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        return {}  # timing_metrics already has the smc-dbc counters
