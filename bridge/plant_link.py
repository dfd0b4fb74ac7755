"""The controller process's view of the plant side: a small backend interface, one per protocol.

``bus.protocol`` in the HIL config picks the backend from
:data:`bridge.hil_config.PROTOCOLS` (``"smc-dbc"`` = :class:`DbcPlantLink`, this module; the
CiA 402 backend adds ``"cia402"``). The controller process only ever calls the methods of
:class:`PlantLink`, so the same process can face the simulated plant or real drives.

Cycle contract (docs/interfaces.md, "Sample timing"): :meth:`PlantLink.wait_cycle` returns the
measurement y(t_k) of cycle k; the controller answers with :meth:`PlantLink.send_command` (k, u_k),
which the plant applies over [t_k, t_k+1).
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from typing import Mapping, Protocol, Sequence

from bridge import codec as cc
from bridge.hil_config import PROTOCOLS
from bridge.safety import SafetyMonitor
from bridge.transport import Transport, open_transport


@dataclass(frozen=True)
class Cycle:
    """One measurement: cycle index ``k``, sample time ``t_s`` = k / rate [s], values by name,
    and the monotonic receive time ``received_ns`` [ns] (time.perf_counter_ns)."""

    k: int
    t_s: float
    meas: dict[str, float]
    received_ns: int = 0


class PlantFinished(Exception):
    """The plant side ended the run (raised by :meth:`PlantLink.wait_cycle`)."""


class PlantLink(Protocol):
    """What the controller process needs from the plant side."""

    def open(self) -> None:
        """Connect (bus, drives); raise a UserError/TransportError if impossible."""

    def wait_cycle(self, timeout_s: float) -> Cycle | None:
        """The next complete measurement, None after ``timeout_s`` [s]; PlantFinished at the end."""

    def send_command(self, k: int, cmd: Mapping[str, float]) -> None:
        """Command u_k [N] answering cycle ``k``."""

    def report(self, state: str, k: int) -> None:
        """Tell the plant side the controller's life-cycle state (RUNNING, HOLD, FINISHED)."""

    def safe_stop(self, reason: str) -> None:
        """Stop commanding (measurements lost or shutdown); the plant side goes safe."""

    def stats(self) -> dict:
        """Counters for metrics.json: frames rejected by reason, clamps, plant states seen."""

    def close(self) -> None:
        """Release the bus (idempotent)."""

    #: Why the link stopped the run by itself (safety limit, drive fault, ...); None: it did not.
    stop_reason: str | None


def make_plant_link(cfg: dict, measurement_names: Sequence[str],
                    command_names: Sequence[str]) -> PlantLink:
    """The backend ``cfg['bus']['protocol']`` names, constructed (not yet opened)."""
    module, _, cls = PROTOCOLS[cfg["bus"]["protocol"]][0].partition(":")
    return getattr(importlib.import_module(module), cls)(cfg, measurement_names, command_names)


@dataclass
class _Pending:
    k: int
    meas: dict[str, float] = field(default_factory=dict)
    frames: set[str] = field(default_factory=set)


class DbcPlantLink:
    """The smc-dbc protocol: HIL_SYNC(k) then the measurement frames of cycle k, E2E-checked.

    Frames of an incomplete cycle are dropped when the next SYNC arrives (counted as
    ``incomplete_cycles``). In realtime a SYNC may skip cycles (the plant missed them).

    ``[safety]`` (:mod:`bridge.safety`): a command or measurement outside the limits is not
    sent; the link reports SAFE_STOP (the plant latches SAFE_ZERO at once) and ends the run
    (:class:`PlantFinished` on the next :meth:`wait_cycle`), ``stop_reason`` says why.
    """

    def __init__(self, cfg: dict, measurement_names: Sequence[str],
                 command_names: Sequence[str]) -> None:
        self.cfg = cfg
        self.codec = cc.Codec(cfg["_dbc_path"], fd=cfg["bus"]["fd"])
        self.meas_names = tuple(measurement_names)
        self.cmd_names = tuple(command_names)
        self.meas_frames = set(self.codec.data_frames(cc.PLANT, self.meas_names))
        self.codec.data_frames(cc.CONTROLLER, self.cmd_names)  # fails early if not carried
        self.period_s = 1.0 / cfg["timing"]["rate_hz"]
        self.realtime = cfg["timing"]["mode"] == "realtime"
        self.meas_ids = frozenset(self.codec.frame(f).frame_id for f in self.meas_frames)
        self.sync_id = self.codec.frame(cc.SYNC).frame_id
        self.transport: Transport | None = None
        self._pending: _Pending | None = None
        self.incomplete_cycles = 0
        self.plant_states: list[tuple[str, int]] = []
        self.safety = SafetyMonitor(cfg.get("safety"), self.period_s)
        self.stop_reason: str | None = None
        self._k = 0

    def open(self) -> None:
        self.transport = open_transport(self.cfg["bus"])

    def wait_cycle(self, timeout_s: float) -> Cycle | None:
        if self.stop_reason is not None:
            raise PlantFinished(self._k)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            msg = self.transport.recv(max(remaining, 0.0))
            if msg is None:
                return None
            cycle = self._on_frame(msg)
            if cycle is not None:
                return cycle

    def _on_frame(self, msg) -> Cycle | None:
        is_data = msg.arbitration_id in self.meas_ids
        expected = self._pending.k if self._pending and is_data else None
        # Realtime: the plant skips cycles it missed, so a SYNC may jump ahead (any counter
        # after the last is accepted; repeated and stale ones are still rejected).
        newest = (self.codec.counter_of(msg)
                  if self.realtime and msg.arbitration_id == self.sync_id else None)
        decoded = self.codec.decode(msg, expected, newest)
        if decoded is None:
            return None
        name, values = decoded
        if name == cc.SYNC:
            if self._pending is not None:
                self.incomplete_cycles += 1
            self._pending = _Pending(int(values["cycle_index"]))
        elif name == cc.PLANT_STATUS:
            return self._on_status(values)
        elif name in self.meas_frames and self._pending is not None:
            self._pending.frames.add(name)
            self._pending.meas.update({n: float(v) for n, v in values.items()
                                       if n in self.meas_names})
            if self._pending.frames == self.meas_frames:
                done, self._pending = self._pending, None
                self._k = done.k
                reason = self.safety.check_measurement(done.meas)
                if reason is not None:
                    self._halt(reason)
                    raise PlantFinished(done.k)
                return Cycle(done.k, done.k * self.period_s, done.meas, time.perf_counter_ns())
        return None

    def _on_status(self, values: dict) -> None:
        state = self.codec.state_name(cc.PLANT_STATUS, values["state"])
        self.plant_states.append((state, int(values["cycle_index"])))
        if state == "FINISHED":
            raise PlantFinished(int(values["cycle_index"]))
        return None

    def send_command(self, k: int, cmd: Mapping[str, float]) -> None:
        if self.stop_reason is not None:
            return
        reason = self.safety.check_command(cmd)
        if reason is not None:
            self._halt(reason)
            return
        self.transport.send(self.codec.encode(cc.COMMAND, cmd, counter=k))

    def _halt(self, reason: str) -> None:
        """Stop commanding for good and tell the plant (it latches SAFE_ZERO)."""
        self.stop_reason = reason
        self.report("SAFE_STOP", self._k)

    def report(self, state: str, k: int) -> None:
        self.transport.send(self.codec.encode(cc.CTRL_STATUS, {
            "state": self.codec.state_code(cc.CTRL_STATUS, state), "cycle_index": k}))

    def safe_stop(self, reason: str) -> None:
        # The plant's command watchdog makes it safe; we only announce that we stopped.
        self.report("HOLD", self._pending.k if self._pending else 0)

    def stats(self) -> dict:
        return {"frames_rejected": self.codec.rejected(), "clamps": dict(self.codec.clamps),
                "stop_reason": self.stop_reason,
                "incomplete_cycles": self.incomplete_cycles,
                "plant_states": [list(s) for s in self.plant_states]}

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

