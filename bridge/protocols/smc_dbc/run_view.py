"""``hil``'s view of the ``smc-dbc`` protocol: the progress counter, the merge of result.csv,
and what the run's metrics and summary say of the protocol (bridge/config/protocols.py)."""

from __future__ import annotations

import can
import numpy as np

from bridge.can import codec as cc
from bridge.config.run_config import RunConfig
from bridge.core.cycle import PHASE_NEXT_BOUNDARY, unwrap_next
from bridge.core.run_logs import merge_run_logs
from smc_hil.errors import ConfigError


class DbcRunView:
    """smc-dbc: the cycle index k is unwrapped (:mod:`bridge.core.cycle`) from the E2E counter
    of the measurement PDU's head frame (no SYNC); u_k is what the plant applied (realtime: ``cmd_k`` in
    plant.csv says which command that was)."""

    def __init__(self, cfg: RunConfig | dict) -> None:
        self.run = RunConfig.of(cfg)
        self.codec = cc.Codec(self.run.dbc_path, fd=self.run.bus.fd)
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

    def refusal(self) -> str | None:
        """Why ``hil`` cannot run this config (None: it can): smc-dbc runs on any bus."""
        return None

    def watchdog_budget_s(self) -> float:
        """The protocol's own watchdog times beyond the [watchdog] cycles [s]: none."""
        return 0.0

    def bus_load_line(self) -> str:
        """``check-config``'s line: frames per cycle (the DBC's layout, classic or FD) and their
        share of the period at the configured bit rates. A realtime config whose frames
        (worst-case stuffing) do not fit the period is refused (ConfigError): the bus could not
        carry them, whatever the transport."""
        bus, rate = self.run.bus, self.run.timing.rate_hz
        frames = self.codec.cycle_frames()
        data_rate = bus.data_bitrate if bus.fd else 0
        lo, hi = (cc.cycle_time_s(self.codec, frames, bus.bitrate, data_rate, s)
                  for s in (False, True))
        rates = f"{bus.bitrate}/{data_rate} bit/s FD" if bus.fd else f"{bus.bitrate} bit/s"
        if self.run.timing.realtime and hi * rate > 1.0:
            raise ConfigError(self.run.source, "timing.rate_hz",
                              f"{rate:g} Hz: the {len(frames)} frames of a cycle need "
                              f"{lo * 1e6:.0f}-{hi * 1e6:.0f} us at {rates}, more than the "
                              f"{1e6 / rate:.0f} us period", f"at most {1.0 / hi:.0f} Hz, or a "
                              "faster bus.bitrate / bus.data_bitrate")
        phase = self.run.timing.phase
        if self.run.timing.realtime and phase < PHASE_NEXT_BOUNDARY and hi * rate > phase:
            # y(t_k) and u_k must both be on the wire by a_k = t_k + phase * period
            raise ConfigError(self.run.source, "timing.actuation_phase",
                              f"value {phase:g}: the {len(frames)} frames of a cycle need "
                              f"{lo * 1e6:.0f}-{hi * 1e6:.0f} us at {rates}, more than the "
                              f"{phase * 1e6 / rate:.0f} us from t_k to a_k",
                              f"{hi * rate:.2f} <= actuation_phase <= 1 at {rate:g} Hz")
        return (f"# bus load of {len(frames)} frames/cycle ({', '.join(frames)}) at {rate:g} Hz, "
                f"{rates}: {lo * 1e6:.0f}-{hi * 1e6:.0f} us = {lo * rate:.0%} (no stuffing) .. "
                f"{hi * rate:.0%} (worst-case stuffing)")

    def control_cycles(self, plant_stats: dict, ctrl_stats: dict) -> int:
        """The run's control cycles: the plant is the cycle master."""
        return plant_stats.get("cycles", 0)

    def deadline_sides(self, plant_stats: dict, ctrl_stats: dict) -> tuple[dict, dict]:
        """({side: deadline misses}, {side: cycles}) of a realtime run: the plant's loop, and
        below actuation phase 1 the commands that missed their instant t_k + phase * period
        (``commands``: a late command costs accuracy as a late cycle does)."""
        if "deadline_misses" not in plant_stats:
            return {}, {}
        cycles = plant_stats.get("cycles", 0)
        misses, by_side = {"plant": plant_stats["deadline_misses"]}, {"plant": cycles}
        if plant_stats.get("actuation_phase", PHASE_NEXT_BOUNDARY) < PHASE_NEXT_BOUNDARY:
            misses["commands"], by_side["commands"] = plant_stats.get("late_commands", 0), cycles
        return misses, by_side

    def timing(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        """Protocol keys of metrics.json's ``timing``: none beyond the plant's own counters."""
        return {}

    @staticmethod
    def summary(timing: dict) -> tuple[str, tuple[str, dict | None], tuple[str, dict | None]]:
        """What ``hil`` prints of a run: (a note on the cycle count, (lateness name, its
        percentiles [us]), (round-trip name, its percentiles [us]))."""
        return "", ("lateness", timing.get("lateness_us")), ("round trip", timing.get("round_trip_us"))
