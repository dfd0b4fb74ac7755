"""A faulty bus between plant and controller for the in-process loop (``ClosedLoop(channel=)``).

Every value crosses it as a real frame of the smc-dbc protocol: the plant side encodes y(t_k)
into the measurement PDU (classic layout: extension and head frame, the head's E2E CRC covering
both), the controller side its command into HIL_CMD, each with :class:`bridge.can.codec.Codec`;
the receivers decode them with their own codec, whose :class:`bridge.can.e2e.E2EReceiver` rejects
and counts. Counters, the echo identity and its lookup, and the watchdogs are the cycle contract
of :mod:`bridge.core.cycle`, as on the bus. Between the two the channel drops, corrupts and
delays the frames, seeded:

- ``loss_probability`` -- each frame, either direction, is lost (a head without its extension
  is rejected as incomplete);
- ``corrupt_probability`` -- each frame gets one random bit flipped after its CRC was computed
  (the receiver rejects it as ``corrupted``);
- ``delay_cycles`` -- measurement frames of cycle k arrive in cycle k + d: the controller
  computes u_k from y(t_k-d) (a transport delay; the E2E check expects the counter k - d, as
  the delayed SYNC of a lockstep bus would announce);
- ``command_jitter`` -- a command frame misses its boundary with this probability and arrives
  one cycle later; the plant's :class:`bridge.core.sync_policy.SyncCommandPolicy` applies it late if
  it is still the newest and young enough, otherwise drops it (the realtime plant's policy).

As on the bus, a cycle without a complete measurement sends no command and counts for the
controller's measurement watchdog (``measurement_cycles``: ``controller.hold()``); a cycle without
a valid command holds the last one and counts for the plant's command watchdog (``command_cycles``:
its ``safe_action``, zero: u = 0, hold: the last valid command). With every probability 0 and no
delay the loop equals ``simulate`` with the codec's quantization hooks bit for bit.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from bridge.can import codec as cc
from bridge.can.bus_faults import copy_frame, flip_bits
from bridge.core.cycle import CommandRing, Watchdog, counter_of, echo_identity, unwrap_latest
from bridge.core.sync_policy import SyncCommandPolicy

Command = dict[str, float]


@dataclass(frozen=True)
class Faults:
    """Fault and watchdog settings of one run (units in the names; probabilities in [0, 1))."""

    loss_probability: float
    corrupt_probability: float
    delay_cycles: int
    command_jitter: float
    command_cycles: int
    safe_action: str
    measurement_cycles: int
    command_max_age_cycles: int


class FaultChannel:
    """The bus of one run; ``exchange`` is the ``ClosedLoop`` channel hook.

    Parameters
    ----------
    faults : what goes wrong, and the watchdogs that react
    controller : the run's controller (``measurement_names``, ``initial_command()``, ``hold()``)
    rng : the run's random generator (seeded by the sweep, so a run is reproducible anywhere)
    dbc_path : the DBC both sides encode with
    """

    def __init__(self, faults: Faults, controller, rng: np.random.Generator,
                 dbc_path=cc.DEFAULT_DBC) -> None:
        self.faults, self.ctl, self.rng = faults, controller, rng
        self.plant_codec, self.ctl_codec = cc.Codec(dbc_path), cc.Codec(dbc_path)
        self.meas_names = tuple(controller.measurement_names)
        self.plant_codec.data_frames(cc.PLANT, self.meas_names)   # fails early if not carried
        self.pdu = self.plant_codec.measurement_pdu
        carried = set(self.plant_codec.payload_names(self.pdu))
        self.echoed = tuple(n for n in self.meas_names if n not in carried)  # by identity
        self.applied: Command = dict(controller.initial_command())
        self.cmd_names = tuple(self.applied)
        self.plant_codec.data_frames(cc.CONTROLLER, self.cmd_names)
        self.acted_k = -1            # cycle of the command acting now (-1: the initial one)
        self.sent = CommandRing(self.cmd_names, self.ctl_codec.quantize_command(self.applied))
        self.policy = SyncCommandPolicy(faults.command_max_age_cycles)
        self.in_flight: defaultdict[int, list] = defaultdict(list)   # arrival cycle -> frames
        self.cmd_in_flight: defaultdict[int, list] = defaultdict(list)
        self.counts = {"frames_lost": 0, "frames_corrupted": 0, "messages_corrupted": 0,
                       "commands_late": 0,
                       "cycles_without_measurement": 0, "cycles_without_command": 0}
        self.measurement_watchdog = Watchdog(faults.measurement_cycles)
        self.command_watchdog = Watchdog(faults.command_cycles, armed=False)
        self.safe_since_k: int | None = None

    # -- the hook ----------------------------------------------------------------------------
    def exchange(self, k: int, meas: Mapping[str, float],
                 control: Callable[[Command], Command]) -> Command:
        """Cycle k: publish y(t_k), let the controller answer what reached it, return the
        command the plant applies over [t_k, t_k+1)."""
        values = {**meas, **self._echo_identity()}
        frames = self.plant_codec.encode_pdu(self.pdu, values, counter=k)
        self._count_message([self._send(self.in_flight, k + self.faults.delay_cycles,
                                        copy_frame(m)) for m in frames])
        received = self._receive_measurement(k)
        if received is not None:
            cmd = control(received)
            msg = self.ctl_codec.encode(cc.COMMAND, cmd, counter=k)
            self.sent.record(k, self.ctl_codec.quantize_command(cmd))
            late = self.rng.random() < self.faults.command_jitter
            self.counts["commands_late"] += late
            self._count_message([self._send(self.cmd_in_flight, k + late, msg)])
        return self._plant_boundary(k)

    def _echo_identity(self) -> dict[str, int]:
        """The command that acted over [t_k-1, t_k), by identity (as the plant process)."""
        echo = echo_identity(self.acted_k,
                             None if self.safe_since_k is None else self.faults.safe_action)
        return {cc.ECHO_CODE: self.plant_codec.echo_code(echo.code), cc.ECHO_COUNTER: echo.counter}

    # -- the wire ----------------------------------------------------------------------------
    def _send(self, line: defaultdict, arrival_k: int, msg) -> bool:
        """Lose, corrupt or queue one frame; True if it was corrupted."""
        if self.rng.random() < self.faults.loss_probability:
            self.counts["frames_lost"] += 1
            return False
        corrupted = self.rng.random() < self.faults.corrupt_probability
        if corrupted:
            flip_bits(msg.data, self.rng)
            self.counts["frames_corrupted"] += 1
        line[arrival_k].append(msg)
        return corrupted

    def _count_message(self, corrupted: list[bool]) -> None:
        # a PDU is judged as one (its head's CRC covers the extension): one reject per message
        self.counts["messages_corrupted"] += any(corrupted)

    # -- controller side ---------------------------------------------------------------------
    def _receive_measurement(self, k: int) -> Command | None:
        """The complete, E2E-valid measurement of cycle k - d, or None (watchdog counted)."""
        j = k - self.faults.delay_cycles
        got: dict[str, float] = {}
        complete = False
        for msg in self.in_flight.pop(k, ()):
            complete |= self.ctl_codec.decode_into(msg, got, expected=counter_of(j)) == self.pdu
        if not complete:
            self.counts["cycles_without_measurement"] += 1
            if self.measurement_watchdog.miss():
                self.ctl.hold()
            return None
        self.measurement_watchdog.valid()
        meas = {n: float(got[n]) for n in self.meas_names if n not in self.echoed}
        if self.echoed:
            acted = self.sent.acted(self.ctl_codec.echo_name(got[cc.ECHO_CODE]),
                                    int(got[cc.ECHO_COUNTER]))
            meas.update({n: acted[n] for n in self.echoed})
        return {n: meas[n] for n in self.meas_names}

    # -- plant side --------------------------------------------------------------------------
    def _plant_boundary(self, k: int) -> Command:
        for msg in self.cmd_in_flight.pop(k, ()):
            decoded = self.plant_codec.decode(msg, newest=k)
            if decoded is not None:
                self.policy.offer(self._cycle_of(msg, k), decoded[1])
        if self.safe_since_k is not None:
            self.policy.discard()
            return dict(self.applied)
        # In process the command of cycle j acts from boundary j (no one-cycle bus delay), so
        # the policy is asked for boundary k + 1: age = k - j.
        chosen = self.policy.select(k + 1)
        if chosen is not None:
            self.applied = {n: float(chosen[1][n]) for n in self.cmd_names}
            self.acted_k = chosen[0]
            self.command_watchdog.valid()
        elif self.command_watchdog.armed:
            self._count_missing_command(k)
        return dict(self.applied)

    def _cycle_of(self, msg, k: int) -> int:
        """Cycle index of an accepted command frame from its 8-bit counter (at most one cycle
        behind k, so the counter resolves it)."""
        return unwrap_latest(self.plant_codec.counter_of(msg), k)

    def _count_missing_command(self, k: int) -> None:
        self.counts["cycles_without_command"] += 1
        if self.command_watchdog.miss():
            self.safe_since_k = k
            if self.faults.safe_action == "zero":
                self.applied = {n: 0.0 for n in self.cmd_names}

    def stats(self) -> dict:
        """Flat counts for metrics: losses, corruptions, rejects by side and reason, policy."""
        out: dict = dict(self.counts)
        for side, codec in (("controller", self.ctl_codec), ("plant", self.plant_codec)):
            out.update({f"rejected_{side}_{r}": n for r, n in codec.rejected().items()})
        out.update({f"commands_{o}": n for o, n in self.policy.counts.items()})
        out["commands_in_flight"] = sum(map(len, self.cmd_in_flight.values()))  # after the end
        out["safe_since_k"] = self.safe_since_k
        return out

