"""Moved from bridge.analysis.monitor (issue 16 layout)."""

from __future__ import annotations

import math

import can

from bridge.can import codec as cc
from bridge.config.run_config import RunConfig
from bridge.core.cycle import COUNTER_MOD, CommandRing, cycle_time_s, unwrap_nearest, unwrap_next
from bridge.protocols.base import Lateness, Shadow, _cycle_row


# -- smc-dbc ------------------------------------------------------------------------------------
class DbcDecoder:
    """smc-dbc frames to cycle rows (see the module doc). :meth:`on_frame` returns the row of
    the previous cycle once the next measurement arrives (its command is then known)."""

    #: The start of a cycle on the trace: (name for labels, what starts it).
    CYCLE_START = ("measurement PDU", "the plant's measurement PDU of cycle k")

    @staticmethod
    def label(cfg: RunConfig) -> str:
        """The protocol as the monitor page names it."""
        return f"smc-dbc (hil_configs/{cfg.bus.dbc})"

    @staticmethod
    def cycle_ids(cfg: RunConfig) -> tuple[int, set[int]]:
        """(the frame ID that starts a cycle, IDs of the controller's command frames): smc-dbc
        has no SYNC, the measurement PDU's head frame (counter k mod 256) starts cycle k."""
        codec = cc.Codec(cfg.dbc_path, fd=cfg.bus.fd)
        return codec.frame(codec.measurement_pdu).frame_id, {codec.frame(cc.COMMAND).frame_id}

    def __init__(self, cfg: RunConfig | dict, scenario) -> None:
        run = RunConfig.of(cfg)
        self.codec = cc.Codec(run.dbc_path, fd=run.bus.fd)
        self.pdu = self.codec.measurement_pdu
        self.head_id = self.codec.frame(self.pdu).frame_id
        self.cmd_id = self.codec.frame(cc.COMMAND).frame_id
        self.period_s = run.timing.period_s
        self.lateness = Lateness(self.period_s, run.timing.realtime)
        self.shadow = Shadow(scenario)
        carried = set(self.codec.payload_names(self.pdu))
        self.echoed = tuple(n for n in self.shadow.names if n not in carried)
        cmd_names = self.codec.payload_names(cc.COMMAND)
        initial = self.codec.quantize_command(
            {n: self.shadow.initial.get(n, 0.0) for n in cmd_names})
        # commands seen, by counter; one not seen is the initial one, so that a monitor
        # joining late does not poison the shadow's integrals
        self.sent = CommandRing(cmd_names, initial, unseen=initial)
        self.k = -1
        self.k_exact = False  # saw the plant's RUNNING status at cycle 0 before measurements
        self.k_joined: int | None = None  # not exact: the first (counter-valued) k seen
        self.pending: list | None = None
        self.pending_counter = -1  # E2E counter of the pending row's cycle
        self.pending_stamp = 0.0
        self.last_stamp = 0.0  # bus time of the latest measurement [s]
        self._values: dict = {}

    def rejected(self) -> dict[str, int]:
        return self.codec.rejected()

    def on_frame(self, msg: can.Message, stamp: float) -> list | None:
        fid = msg.arbitration_id
        newest = self.codec.counter_of(msg) if fid in (self.head_id, self.cmd_id) else None
        values = self._values
        values.clear()
        name = self.codec.decode_into(msg, values, newest=newest)
        if name == self.pdu:
            return self._measurement(values, self.codec.counter_of(msg), stamp)
        if name == cc.COMMAND:
            self._command(values, self.codec.counter_of(msg), stamp)
        elif name == cc.PLANT_STATUS and self.k < 0 and values.get("cycle_index") == 0:
            self.k_exact = True
        return None

    def flush(self) -> list | None:
        """The pending row (no next measurement came: end of the run or a pause)."""
        row, self.pending = self.pending, None
        return row

    def lost_frames(self, n: int) -> None:
        """The bus says ``n`` frames were lost before the next one. In lockstep (no time grid)
        256 or more may hide a whole turn of the counter: k is unknown from then on (shown as
        null, never wrong); realtime finds k from the bus time (:meth:`_unwrap`)."""
        if n >= COUNTER_MOD and not self.lateness.realtime and self.k_exact:
            self.k_exact, self.k_joined = False, self.k

    def _unwrap(self, counter: int, stamp: float) -> int:
        """Cycle k of a measurement with ``counter`` at bus time ``stamp`` [s]. The counter
        alone repeats every 256 cycles: a monitor stalled that long (its receive queue full,
        issue 21) would take cycle k + 256 for k. In realtime cycles are ``period`` apart on
        the bus, so the time since the previous measurement says which turn it is."""
        k = unwrap_next(counter, self.k)  # the first PDU seen (self.k = -1): k = its counter
        if not self.lateness.realtime or self.k < 0:
            return k
        nearest = unwrap_nearest(counter, self.k + round((stamp - self.last_stamp) / self.period_s))
        return nearest if nearest > self.k else k

    def _measurement(self, values: dict, counter: int, stamp: float) -> list | None:
        k = self.k = self._unwrap(counter, stamp)
        self.last_stamp = stamp
        meas = {n: float(values[n]) for n in self.shadow.names if n not in self.echoed}
        if self.echoed:
            acted = self.sent.acted(self.codec.echo_name(values[cc.ECHO_CODE]),
                                    int(values[cc.ECHO_COUNTER]))
            meas.update({n: acted[n] for n in self.echoed})
        meas.setdefault("lambda", float(values.get("lambda", math.nan)))
        if self.k_exact:
            shown_k, t = k, cycle_time_s(k, self.period_s)
            sig = self.shadow.step(t, meas, self.period_s)
        else:  # joined late: t_k unknown, so no references and no s (never a wrong value)
            self.k_joined = k if self.k_joined is None else self.k_joined
            shown_k, t, sig = None, cycle_time_s(k - self.k_joined, self.period_s), {}
        row = self.flush()
        self.pending = _cycle_row(shown_k, t, meas, sig, None,
                                  self.lateness.of(k, stamp), None)
        self.pending_counter, self.pending_stamp = counter, stamp
        return row

    def _command(self, values: dict, counter: int, stamp: float) -> None:
        cmd = {n: float(v) for n, v in values.items()}
        self.sent.record(counter, cmd)
        row = self.pending
        if row is not None and self.pending_counter == counter and row[6] is None:
            row[6], row[7] = cmd.get("u1"), cmd.get("u2")
            row[11] = (stamp - self.pending_stamp) * 1e6
