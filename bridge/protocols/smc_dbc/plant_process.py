"""``smc-hil plant --config FILE``: step the plant FMU and talk the smc-dbc protocol on CAN.

The plant is the cycle master; what acts when, the counters, the echo identity, the sequence
rules and the command watchdog are the cycle contract of :mod:`bridge.core.cycle`. Cycle k:
publish the measurement PDU of y(t_k) (no SYNC frame; classic CAN: HIL_MEAS_EXT then HIL_MEAS,
FD: HIL_MEAS_FD); take the command CMD(k); step [t_k, t_k+1) with it.

- lockstep: wait for CMD(k) up to ``timing.lockstep_timeout_s``; a timeout is one missed cycle
  (the last valid command is held for it);
- realtime (as synchronous drives, :mod:`bridge.core.sync_policy`): at the wall-clock boundary t_k
  (:class:`bridge.core.cycle_engine.CycleEngine`) the plant applies CMD(k-1) -- or a late older one, at most
  ``timing.command_max_age_cycles`` old -- then publishes y(t_k), already computed, then steps
  [t_k, t_k+1) and reads the bus until the next boundary. Whole missed periods are stepped
  without publishing (skipped, counted). plant.csv then has ``cmd_k``, the cycle whose command
  was applied (-1: the initial command). The command watchdog arms with the first valid command
  received: start-up of the controller is not a fault.
- actuation phase (``timing.actuation_phase`` below 1, :mod:`bridge.core.cycle`): u_k acts from
  a_k = t_k + phase * period. Lockstep: publish y(t_k), step [t_k, a_k) with the command in
  force, wait for CMD(k), step [a_k, t_k+1) with it (bit for bit ``simulate --actuation-phase``).
  Realtime: at the boundary t_k publish y(t_k) and step [t_k, a_k) with the command in force; at
  the wall-clock instant a_k apply the newest command for cycle k (the policy with no transport
  delay; an older one, late, within ``timing.command_max_age_cycles``), step [a_k, t_k+1). A
  command that arrives after its instant is counted (``late_commands``; with a phase below 1
  also a deadline side, ``commands``, of the run) and acts from a later instant at best.

Start (docs/protocol.md): the plant reports INIT, then publishes nothing until the controller
announces READY (HIL_CTRL_STATUS, repeated until its first measurement; at most
``timing.ready_timeout_s``, absent: READY_TIMEOUT_S, else it ends incomplete); only then RUNNING
and y(t_0). End: after N cycles it publishes y(t_N) and reports FINISHED with cycle_index N.

Safety: a ``[safety]`` table makes the plant check every command it receives with the one
:class:`bridge.core.safety.SafetyMonitor`, as a drive checks its limits; a violation, or the
controller's SAFE_STOP status, latches SAFE_ZERO at once (u = 0). A run in which the plant went
safe exits 4 (:mod:`smc_hil.exit_codes`), the reason in plant_stats.json's ``safe_reason``.

Command watchdog: when it trips (``watchdog.command_cycles``) the plant applies
``watchdog.safe_action`` (``zero``: u = 0; ``hold``: the last valid command),
reports SAFE_ZERO / SAFE_HOLD in HIL_PLANT_STATUS, and stays safe (latching, as a drive) while it
runs the remaining cycles without waiting.
"""

from __future__ import annotations

import argparse
import enum
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from bridge.can import codec as cc
from bridge.can.bus_faults import attach_fault_log, fault_stats, open_side
from bridge.can.raw_frames import raw_path, send_frames, skipped_frames
from bridge.can.transport import Transport, TransportIOError
from bridge.config.hil_config import add_run_arguments, controller_interface, cycle_count, load_run
from bridge.config.run_config import RunConfig
from bridge.core.cycle import (
    COUNTER_MOD,
    PHASE_AT_SAMPLE,
    PHASE_NEXT_BOUNDARY,
    Echo,
    Watchdog,
    actuation_delay_cycles,
    counter_of,
    cycle_time_s,
    echo_identity,
    sub_steps,
    unwrap_latest,
)
from bridge.core.cycle_engine import CycleEngine, RowRing, apply_settings
from bridge.core.lifecycle import DurationLog, EventLog, Lifecycle, RowLog, StopFlag, percentiles_us, write_json
from bridge.core.safety import SafetyMonitor
from bridge.core.sync_policy import SyncCommandPolicy
from bridge.plant.plant_map import make_plant
from smc_hil import exit_codes
from smc_hil.paths import prepare_out_dir

#: Delay between opening the bus and the first realtime deadline (peers settle) [s].
REALTIME_START_DELAY_S = 0.2
#: Start handshake: how long the plant waits for the controller's READY when
#: ``timing.ready_timeout_s`` is absent [s] (a controller started by hand), and how often it
#: re-checks its stop flag meanwhile [s].
READY_TIMEOUT_S = 60.0
READY_POLL_S = 0.1


class PlantState(enum.Enum):
    INIT = 0
    RUNNING = 1
    SAFE_ZERO = 2
    SAFE_HOLD = 3
    FINISHED = 4
    FAULT = 5


S = PlantState
TRANSITIONS = {
    S.INIT: {S.RUNNING, S.FINISHED, S.FAULT},
    S.RUNNING: {S.SAFE_ZERO, S.SAFE_HOLD, S.FINISHED, S.FAULT},
    S.SAFE_ZERO: {S.FINISHED, S.FAULT},
    S.SAFE_HOLD: {S.FINISHED, S.FAULT},
    S.FINISHED: set(),
    S.FAULT: set(),
}


class PlantLoop:
    """The plant side of one run, independent of how the plant and the bus were made.

    Parameters
    ----------
    config : the typed run config (:class:`bridge.config.run_config.RunConfig`)
    plant : object with ``outputs() -> dict`` and ``step(t, h, inputs) -> dict`` (FmuPlant)
    transport : an open :class:`bridge.can.transport.Transport`
    out_dir : where plant.csv, plant_events.jsonl and plant_stats.json are written
    measurement_names, command_names : what the controller measures and commands
    initial_command : u held before the first valid command (and by safe_action = hold)
    n_cycles : cycles to run (duration * rate)
    """

    def __init__(self, config: RunConfig, plant, transport: Transport, out_dir: Path,
                 measurement_names: Sequence[str], command_names: Sequence[str],
                 initial_command: Mapping[str, float], n_cycles: int) -> None:
        self.config, self.plant, self.bus = config, plant, transport
        # frames as bytes into the compiled codec and back (bridge/can/raw_frames.py)
        self.frames = raw_path(transport) if transport is not None else None
        self._values: dict = {}  # decoded payloads, reused frame after frame
        self.codec = cc.Codec(config.dbc_path, fd=config.bus.fd)
        self.meas_names, self.cmd_names = tuple(measurement_names), tuple(command_names)
        self.codec.data_frames(cc.PLANT, self.meas_names)  # fails early if not carried
        self.pdu = self.codec.measurement_pdu
        self.period_s = config.timing.period_s
        self.n_cycles = n_cycles
        self.realtime = config.timing.realtime
        out_dir.mkdir(parents=True, exist_ok=True)
        self.out_dir = out_dir
        self.events = EventLog(out_dir / "plant_events.jsonl")
        self.state = Lifecycle(TRANSITIONS, S.INIT, self.events)
        attach_fault_log(transport, self.events.event)  # [faults]: every injected fault
        self.applied = {n: float(initial_command.get(n, 0.0)) for n in self.cmd_names}
        # the command that acted over [t_k-1, t_k), by identity (echo_code, echo_counter)
        self.echo = {cc.ECHO_CODE: self.codec.echo_code(Echo.INITIAL), cc.ECHO_COUNTER: 0}
        self.safety = SafetyMonitor(config.safety and config.safety.limits(), self.period_s)
        self.safe_reason: str | None = None
        self.fresh: dict[str, float] | None = None
        # realtime: armed by the first valid command received; lockstep: from the start
        self.watchdog = Watchdog(config.watchdog.command_cycles, armed=not self.realtime)
        self.sent_ns_by_counter = [0] * COUNTER_MOD  # publish time of cycle k at k mod 256 [ns]
        self.published_k = -1
        self.applied_k = -1
        self.phase = config.timing.phase
        # two plant steps per cycle, [t_k, a_k) and [a_k, t_k+1) (phase 0 and 1: one step)
        self.split = PHASE_AT_SAMPLE < self.phase < PHASE_NEXT_BOUNDARY
        self.policy = SyncCommandPolicy(config.timing.command_max_age_cycles,
                                        actuation_delay_cycles(self.phase))
        self.cmd_id = self.codec.frame(cc.COMMAND).frame_id
        self.round_trip_ns = DurationLog()  # [ns] constant memory over hours of cycles
        self.late_commands = 0
        self.command_lost = False  # lockstep: this cycle's command came and was rejected
        self.controller_states: list[tuple[str, int]] = []
        self.controller_ready = False  # the start handshake: READY (or a later state) seen
        self.stop = StopFlag()
        self.rows: RowLog | None = None
        self.k = 0

    # -- bus -------------------------------------------------------------------------------
    def publish(self, k: int, outputs: Mapping[str, float]) -> None:
        """The measurement PDU of cycle k: y(t_k) and the command that acted over
        [t_k-1, t_k) by identity (its counter k mod 256 triggers the controller's cycle)."""
        values = {**outputs, **self.echo}
        self.sent_ns_by_counter[counter_of(k)] = time.perf_counter_ns()
        self.published_k = k
        # the PDU's frames in one go (the unix bus: one datagram, one wake-up per peer)
        send_frames(self.frames, [(m.arbitration_id, m.data, m.is_fd, m.bitrate_switch)
                                  for m in self.codec.encode_pdu(self.pdu, values, counter=k)])

    def _send(self, msg) -> None:
        """A frame of the codec's reused Message, by its bytes (the raw path)."""
        self.frames.send_raw(msg.arbitration_id, msg.data, is_fd=msg.is_fd, is_extended_id=False,
                             bitrate_switch=msg.bitrate_switch)

    def report(self, k: int) -> None:
        self._send(self.codec.encode_into(cc.PLANT_STATUS, {
            "state": self.codec.state_code(cc.PLANT_STATUS, self.state.state.name),
            "cycle_index": k}))

    def receive(self, k: int, timeout_s: float) -> bool:
        """Handle frames until CMD(k) arrived (True) or ``timeout_s`` [s] passed (False)."""
        deadline = time.monotonic() + timeout_s
        self.command_lost = False
        while self.fresh is None and self.state.state is S.RUNNING:
            msg = self.frames.recv_raw(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                return False
            self._on_frame(msg, k)
            if self.command_lost:  # no second one comes: a missed cycle now, not after timeout_s
                return False
        return True

    def _on_frame(self, msg, k: int) -> None:
        is_cmd = msg.arbitration_id == self.cmd_id
        corrupted = self.codec.receiver.rejected["corrupted"]
        values = self._values
        name = self.codec.decode_raw_into(msg.arbitration_id, msg.data, values,
                                          k if is_cmd else None)
        if name is None:
            if is_cmd and self.codec.receiver.last_reason == "stale":
                self.late_commands += 1
            elif is_cmd and self.codec.receiver.rejected["corrupted"] > corrupted:
                # lockstep: the controller answers y(t_k) with one command; a corrupted frame of
                # the command ID while waiting is that answer, lost (an older one arrives with a
                # valid CRC: stale or repeated)
                self.command_lost = not self.realtime
            return
        if name == cc.COMMAND:
            self.record_round_trip(k)
            self.fresh = self._checked({n: float(values[n]) for n in self.cmd_names}, k)
        elif name == cc.CTRL_STATUS:
            self._on_status(values)

    def _rejected(self) -> dict[str, int]:
        """The codec's rejects; error and remote frames (skipped by the raw path) as unknown."""
        rejected = self.codec.rejected()
        rejected["unknown"] += skipped_frames(self.frames)
        return rejected

    def record_round_trip(self, j: int) -> None:
        """A command for cycle j arrived: time since y(t_j) was published [ns]."""
        self.round_trip_ns.append(time.perf_counter_ns() - self.sent_ns_by_counter[counter_of(j)])

    def _on_status(self, values: Mapping[str, float]) -> None:
        state = self.codec.state_name(cc.CTRL_STATUS, values["state"])
        if state == "READY" and self.controller_ready:
            return  # the handshake's repeats until y(t_0) reached the controller
        self.controller_ready = True  # READY, or any state of a controller already on the bus
        self.controller_states.append((state, int(values["cycle_index"])))
        self.events.event("controller_state", state=state, k=int(values["cycle_index"]))
        if state == "SAFE_STOP" and self.state.state is S.RUNNING:
            self.go_safe(self.k, "controller stopped for safety", action="zero")

    def await_ready(self) -> bool:
        """The start handshake (docs/protocol.md): report INIT, then publish nothing until the
        controller announces itself (HIL_CTRL_STATUS READY, repeated by a controller waiting
        for its first measurement). INIT is repeated every READY_POLL_S meanwhile, so a
        controller (or a conformance check) that joins later sees it too. False after
        ``timing.ready_timeout_s`` or a stop signal."""
        timeout = self.config.timing.ready_timeout_s
        if timeout is None:
            timeout = READY_TIMEOUT_S
        deadline = time.monotonic() + timeout
        next_init = 0.0
        while not self.controller_ready and not self.stop:
            now = time.monotonic()
            if now >= deadline:
                self.events.event("no_ready", timeout_s=timeout)
                return False
            if now >= next_init:
                self.report(0)  # INIT: the plant is on the bus
                next_init = now + READY_POLL_S
            msg = self.frames.recv_raw(max(min(deadline, next_init) - now, 0.0))
            if msg is not None and msg.arbitration_id != self.cmd_id:  # no command before y(t_0)
                self._on_frame(msg, 0)
        return self.controller_ready

    def _checked(self, cmd: dict[str, float], k: int) -> dict[str, float] | None:
        """``cmd`` if within ``[safety]``; else latch SAFE_ZERO and return None."""
        reason = self.safety.check_command(cmd)
        if reason is None:
            return cmd
        if self.state.state is S.RUNNING:
            self.go_safe(k, reason, action="zero")
        return None

    # -- realtime reception ----------------------------------------------------------------
    def _on_frame_realtime(self, msg) -> None:
        """Commands for any published cycle after the last accepted one are offered to the
        policy (the controller may skip cycles); nothing newer than y(t_P) can exist."""
        newest = self.published_k if msg.arbitration_id == self.cmd_id else None
        values = self._values
        name = self.codec.decode_raw_into(msg.arbitration_id, msg.data, values, newest=newest,
                                          replace=True)
        if name is None:
            return
        if name == cc.COMMAND:
            p = self.published_k
            j = unwrap_latest(self.codec.counter_of(msg), p)
            cmd = self._checked({n: float(values[n]) for n in self.cmd_names}, p)
            if self.codec.receiver.replaced:  # the command accepted for j was a replay
                self.replace_offer(j, cmd)
                return
            self.record_round_trip(j)
            if cmd is not None:
                self.offer(j, cmd)
        elif name == cc.CTRL_STATUS:
            self._on_status(values)

    def replace_offer(self, j: int, cmd: dict[str, float] | None) -> None:
        """The genuine command of cycle j came after a replayed copy of an older one with the
        same counter (E2E ``masquerade``, told apart): it takes the replay's place if that is
        still pending; once applied at a boundary nothing can be undone."""
        pending = self.policy.pending
        if cmd is not None and pending is not None and pending[0] == j:
            self.policy.pending = (j, dict(cmd))

    def offer(self, j: int, cmd: dict[str, float]) -> None:
        """A valid command computed from y(t_j) arrived. It arms the command watchdog even if
        it turns out too old to apply: a controller whose every command comes too late is as
        good as none, and the plant must go safe, not sit at u(0) for ever."""
        self.watchdog.arm()
        self.policy.offer(j, cmd)

    def poll(self) -> None:
        """Handle one frame if one is waiting (non-blocking; the pacer's spin calls it)."""
        msg = self.frames.recv_raw(0.0)
        if msg is not None:
            self._on_frame_realtime(msg)

    def receive_until(self, pacer: CycleEngine, k: int) -> None:
        """Handle frames until ``spin_s`` before boundary k (the pacer polls the rest)."""
        while (remaining := pacer.remaining_s(k)) > 0:
            msg = self.frames.recv_raw(remaining)
            if msg is not None:
                self._on_frame_realtime(msg)

    def apply_at_boundary(self, k: int) -> None:
        """Instant k (boundary t_k; below phase 1 a_k): the policy's command, or a cycle
        without one (watchdog)."""
        if self.state.state is not S.RUNNING:
            self.policy.discard(k)
            return
        chosen = self.policy.select(k)
        if chosen is not None:
            self.applied_k, self.applied = chosen
            self.watchdog.valid()
            return
        self.count_missing_command(k)  # not armed yet: hold u(0), as a drive not yet enabled

    # -- one cycle -------------------------------------------------------------------------
    def take_command(self, k: int) -> None:
        """Apply the fresh command, or count a cycle without one (watchdog)."""
        if self.state.state is S.RUNNING and self.fresh is not None:
            self.applied, self.applied_k = self.fresh, k
            self.watchdog.valid()
        elif self.state.state is S.RUNNING:
            self.count_missing_command(k)
        self.fresh = None

    def count_missing_command(self, k: int) -> None:
        """Cycle k had no valid command: go safe when the command watchdog trips."""
        if self.watchdog.miss():
            self.go_safe(k, f"watchdog: no valid command for {self.watchdog.missed} cycles")

    def go_safe(self, k: int, reason: str, action: str | None = None,
                report: bool = True) -> None:
        """Latch a safe action (zero: u = 0, no controller command acts; hold: the last valid
        one; default the watchdog's ``safe_action``) and report it (unless the bus is gone)."""
        action = action or self.config.watchdog.safe_action
        if action == "zero":
            self.applied = {n: 0.0 for n in self.cmd_names}
            self.applied_k = -1
        self.safe_reason = reason
        self.state.to(S.SAFE_ZERO if action == "zero" else S.SAFE_HOLD, k=k, reason=reason)
        if report:
            self.report(k)

    def step_before_phase(self, k: int) -> None:
        """Below phase 1: step [t_k, a_k) with the command in force (before u_k can act)."""
        if self.split:
            first = sub_steps(k, self.period_s, self.phase)[0]
            self.plant.step(first.t_s, first.h_s, self.applied)

    def step(self, k: int, outputs: Mapping[str, float]) -> dict[str, float]:
        """Log y(t_k) with u_k and step [t_k, t_k+1) (split: the rest, [a_k, t_k+1))."""
        t = cycle_time_s(k, self.period_s)
        self.rows.row({"k": k, "t": t, **outputs,
                       **{f"{n}_applied": v for n, v in self.applied.items()},
                       "safe": float(self.state.state in (S.SAFE_ZERO, S.SAFE_HOLD)),
                       "cmd_k": self.applied_k})
        if self.split:
            rest = sub_steps(k, self.period_s, self.phase)[1]
            outputs = self.plant.step(rest.t_s, rest.h_s, self.applied)
        else:
            outputs = self.plant.step(t, self.period_s, self.applied)
        self.echo = self.echo_identity()  # what acted over [t_k, t_k+1): echoed with y(t_k+1)
        return outputs

    def echo_identity(self) -> dict[str, int]:
        """The applied command by identity (:func:`bridge.core.cycle.echo_identity`)."""
        state = self.state.state
        echo = echo_identity(self.applied_k, "zero" if state is S.SAFE_ZERO
                             else "hold" if state is S.SAFE_HOLD else None)
        return {cc.ECHO_CODE: self.codec.echo_code(echo.code), cc.ECHO_COUNTER: echo.counter}

    # -- the run ---------------------------------------------------------------------------
    def run(self) -> int:
        """Run all cycles; returns the process exit status (0 = all cycles done)."""
        self.plant.set_inputs(self.applied)  # as simulate: y(t0) reflects the initial command
        outputs = dict(self.plant.outputs())
        log = RowRing if self.realtime else RowLog  # realtime: no file I/O inside the cycle
        self.rows = log(self.out_dir / "plant.csv",
                        ["k", "t", *outputs, *(f"{n}_applied" for n in self.cmd_names), "safe",
                         *(["cmd_k"] if self.realtime else [])])
        try:
            if not self.await_ready():
                self.state.to(S.FINISHED, k=0, reason="no controller announced READY")
                return exit_codes.INCOMPLETE
            self.state.to(S.RUNNING, k=0)
            self._serve(outputs)
        except TransportIOError as exc:
            self.bus_lost(exc)
        except Exception as exc:
            self.state.to(S.FAULT, k=self.k, error=repr(exc))
            raise
        finally:
            self._report_quietly()
            self.finish()
        if self.k != self.n_cycles:
            return exit_codes.INCOMPLETE
        return exit_codes.WENT_SAFE if self.safe_reason else exit_codes.OK

    def _serve(self, outputs: dict[str, float]) -> None:
        """All cycles, then y(t_N) (the controller's last row, as in simulate)."""
        self.report(0)
        outputs = self._lockstep(outputs) if not self.realtime else self._realtime(outputs)
        if self.stop:
            self.events.event("stopped", signal=self.stop.reason, k=self.k)
        self.publish(self.k, outputs)
        self.rows.row({"k": self.k, "t": cycle_time_s(self.k, self.period_s), **outputs,
                       **{f"{n}_applied": v for n, v in self.applied.items()}})
        self.state.to(S.FINISHED, k=self.k)

    def bus_lost(self, exc: TransportIOError) -> None:
        """The bus failed (the embedded server died, the interface went away): as a drive on
        bus-off, latch SAFE_ZERO at once -- no command can arrive any more -- and end the run."""
        if self.state.state is S.RUNNING:
            self.go_safe(self.k, f"bus lost: {exc}", action="zero", report=False)
        self.state.to(S.FINISHED, k=self.k, reason="bus lost")

    def _report_quietly(self) -> None:
        """The final status frame; a failure to send it (the bus may be what failed) is logged
        and never masks the exception that ended the run, nor skips :meth:`finish`."""
        try:
            self.report(self.k)
        except Exception as exc:
            self.events.event("report_failed", error=repr(exc))

    def _lockstep(self, outputs):
        timeout = self.config.timing.lockstep_timeout_s
        while self.k < self.n_cycles and not self.stop:
            self.publish(self.k, outputs)
            self.step_before_phase(self.k)
            if self.state.state is S.RUNNING:
                self.receive(self.k, timeout)
            self.take_command(self.k)
            outputs = self.step(self.k, outputs)
            self.k += 1
        return outputs

    def _realtime(self, outputs):
        """The cycle engine paces; whole missed periods are stepped without publishing."""
        apply_settings(self.config.timing.realtime_settings(), self.events.event)
        engine = self.pacer = self.config.timing.cycle_engine(self.n_cycles + 1)
        engine.start(time.perf_counter_ns() + round(REALTIME_START_DELAY_S * 1e9))
        try:
            while self.k < self.n_cycles and not self.stop:
                self.receive_until(engine, self.k)
                skipped = engine.wait(self.k, self.poll)
                if self.split:
                    outputs = self._phase_cycle(engine, outputs)
                else:
                    self.apply_at_boundary(self.k)
                    self.publish(self.k, outputs)  # y(t_k), computed in the previous cycle
                    outputs = self.step(self.k, outputs)
                self.k += 1
                for _ in range(min(skipped, self.n_cycles - self.k)):  # skip, never burst
                    self.step_before_phase(self.k)
                    self.apply_at_boundary(self.k)
                    outputs = self.step(self.k, outputs)
                    self.k += 1
                engine.slack(self.rows)
            if not self.stop:
                self.receive_until(engine, self.k)
                engine.wait(self.k, self.poll)  # y(t_N) at its boundary, as every sample
        finally:
            engine.stop()
        return outputs

    def _phase_cycle(self, engine: CycleEngine, outputs):
        """One realtime cycle below phase 1: y(t_k) out, [t_k, a_k) stepped with the command
        in force, the newest command for cycle k applied at the wall-clock instant a_k (frames
        are read meanwhile), [a_k, t_k+1) stepped with it."""
        self.publish(self.k, outputs)  # y(t_k), computed in the previous cycle
        self.step_before_phase(self.k)
        while (remaining := engine.remaining_s(self.k, self.phase)) > 0:
            msg = self.frames.recv_raw(remaining)  # bytes, no can.Message (raw path)
            if msg is not None:
                self._on_frame_realtime(msg)
        engine.sleep_until(engine.deadline_ns(self.k, self.phase), self.poll)
        self.apply_at_boundary(self.k)
        return self.step(self.k, outputs)

    def finish(self) -> None:
        pacer = getattr(self, "pacer", None)
        if self.rows:
            self.rows.close()  # first: a realtime ring drains its last rows
        write_json(self.out_dir / "plant_stats.json", {
            "cycles": self.k, "cycles_planned": self.n_cycles,
            "mode": self.config.timing.mode, "final_state": self.state.state.name,
            "safe_reason": self.safe_reason,
            "deadline_misses": pacer.missed if pacer else 0,
            "lateness": percentiles_us(pacer.lateness_ns() if pacer else []),
            "cycle_accounting": pacer.stats() if pacer else None,
            "round_trip": percentiles_us(self.round_trip_ns),
            "late_commands": self.late_commands + self.policy.late_arrivals,
            "actuation_phase": self.phase,
            "commands": dict(self.policy.counts) if self.realtime else None,
            "frames_rejected": self._rejected(), "clamps": dict(self.codec.clamps),
            "faults": fault_stats(self.bus),
            "controller_states": [list(s) for s in self.controller_states],
            "stopped_by": self.stop.reason})
        self.events.close()


# -- command line ----------------------------------------------------------------------------
EPILOG = """\
configs with bus.protocol = "smc-dbc": hil_configs/default.toml (embedded, lockstep),
realtime.toml (wall-clock paced), vcan.toml (SocketCAN vcan0).
examples (normally started by `smc-hil hil`, which passes the embedded server's port):
  smc-hil plant --config hil_configs/vcan.toml --out runs/p      # then: smc-hil controller ...
  smc-hil plant --config hil_configs/default.toml --set bus.port=PORT --duration 2 --out runs/p
writes DIR/plant.csv (row k: y(t_k), u_applied over [t_k, t_k+1) -- from a_k at an actuation
phase --, safe; realtime: cmd_k),
DIR/plant_events.jsonl and DIR/plant_stats.json (cycles, deadline misses, lateness, commands).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    add_run_arguments(parser, "folder for plant.csv and logs", "runs/plant")


def run(args: argparse.Namespace) -> int:
    cfg, scenario = load_run(args)
    iface = controller_interface(cfg, scenario)  # run.toml's [interface]: no controller built
    n_cycles = cycle_count(cfg, scenario)
    config = RunConfig.of(cfg)
    with make_plant(scenario) as plant, open_side(config.bus, config.faults, "plant") as bus:
        loop = PlantLoop(config, plant, bus, prepare_out_dir(args.out), iface.measurement_names,
                         iface.command_names, dict(iface.initial_command), n_cycles)
        return loop.run()


