"""Moved from bridge.hil.run (issue 16 layout)."""

from __future__ import annotations
import argparse
import csv
import enum
import importlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Protocol
import can
import numpy as np
from tqdm import tqdm
from bridge.can import codec as cc
from bridge.core.cycle import cycle_time_s, period_s, unwrap_next
from bridge.hil.hil_config import (PROTOCOLS, add_run_arguments, child_args, controller_interface,
                                   cycle_count, derive_interface, load_run, load_run_scenario)
from bridge.hil.run_config import ControllerInterface, write_run_files
from bridge.hil.cycle_engine import set_realtime_priority
from bridge.hil.lifecycle import write_json
from bridge.can.transport import EmbeddedServer, is_real_bus, open_transport
from smc_hil.cli import COMMANDS
from smc_hil import exit_codes
from smc_hil.errors import UserError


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
        from bridge.core.run_logs import merge_run_logs
        return merge_run_logs(plant_rows, ctrl_rows, dt)

    def report(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        return {}  # timing_metrics already has the smc-dbc counters
