"""The controller process's view of the plant side: a small backend interface, one per protocol.

``bus.protocol`` in the HIL config picks the backend from
:data:`bridge.config.hil_config.PROTOCOLS` (``"smc-dbc"`` = :class:`DbcPlantLink`, this module; the
CiA 402 backend adds ``"cia402"``). The controller process only ever calls the methods of
:class:`PlantLink`, so the same process can face the simulated plant or real drives.

Cycle contract (:mod:`bridge.core.cycle`): :meth:`PlantLink.wait_cycle` returns the
measurement y(t_k) of cycle k; the controller answers with :meth:`PlantLink.send_command` (k, u_k).
"""

from __future__ import annotations

import functools
import os
import sys
import time
from collections.abc import Mapping, Sequence

from bridge.can import codec as cc
from bridge.can.bus_faults import fault_stats, open_side
from bridge.can.raw_frames import FrameReader, RawFrame, RawFrameBus, raw_path, skipped_frames
from bridge.can.transport import Transport, TransportIOError
from bridge.config.hil_config import run_cycle_count, run_interface
from bridge.config.run_config import RunConfig
from bridge.core.cycle import CommandRing, cycle_time_s, lockstep_expected, unwrap_next
from bridge.core.link import Cycle, PlantFinished
from bridge.core.safety import SafetyMonitor
from bridge.protocols.smc_dbc.cycle_kernel import (
    LAW_FAILED,
    NONE,
    RECV_FAILED,
    TIMEOUT,
    CycleKernel,
    KernelCycle,
    NotCompiled,
    why_python,
)

#: Start handshake (docs/protocol.md): the controller repeats HIL_CTRL_STATUS READY this often
#: until its first measurement is accepted, so a plant that joins later still sees one [s].
READY_REPEAT_S = 0.1
#: Plant states after which the controller stops commanding and ends the run (exit 4).
PLANT_SAFE_STATES = ("SAFE_ZERO", "SAFE_HOLD", "FAULT")


class DbcPlantLink:
    """The smc-dbc protocol: the measurement PDU of cycle k (E2E-checked, no SYNC frame)
    starts the controller's cycle k.

    k, the sequence rules (lockstep: the next cycle; realtime: any after the last) and the echo
    lookup of a measured command name (u2 of the adaptive law) are the cycle contract of
    :mod:`bridge.core.cycle`. A PDU whose classic extension frame was lost is dropped
    (``incomplete_cycles``).

    ``[safety]`` (:mod:`bridge.core.safety`): a command or measurement outside the limits is not
    sent; the link reports SAFE_STOP (the plant latches SAFE_ZERO at once) and ends the run
    (:class:`PlantFinished` on the next :meth:`wait_cycle`), ``stop_reason`` says why.

    The protocol's start and end (docs/protocol.md): until the first measurement is accepted
    the link repeats HIL_CTRL_STATUS READY every :data:`READY_REPEAT_S`; a plant status
    SAFE_ZERO, SAFE_HOLD or FAULT ends the run (``stop_reason``, ``plant_went_safe``: the
    controller holds and exits 4); the run also ends when the planned cycles ran: after y(t_N)
    (N = duration x rate), or when nothing follows the measurement of cycle N-1 within a
    cycle's timeout -- a plant that sends no FINISHED does not keep the controller waiting.
    """

    def __init__(self, config: RunConfig, measurement_names: Sequence[str],
                 command_names: Sequence[str]) -> None:
        self.config = config
        self.codec = cc.Codec(config.dbc_path, fd=config.bus.fd)
        self.meas_names = tuple(measurement_names)
        self.cmd_names = tuple(command_names)
        self.codec.data_frames(cc.PLANT, self.meas_names)  # fail early if not carried
        self.codec.data_frames(cc.CONTROLLER, self.cmd_names)
        self.pdu = self.codec.measurement_pdu
        carried = set(self.codec.payload_names(self.pdu))
        self.echoed = tuple(n for n in self.meas_names if n not in carried)  # by identity
        self._carried = tuple(n for n in self.meas_names if n not in self.echoed)
        self.period_s = config.timing.period_s
        self.realtime = config.timing.realtime
        self.pdu_id = self.codec.frame(self.pdu).frame_id
        self.transport: Transport | None = None
        #: The transport's raw-frame path: frames as bytes into the compiled codec and back.
        self.frames: RawFrameBus | None = None
        self.plant_states: list[tuple[str, int]] = []
        self.safety = SafetyMonitor(config.safety and config.safety.limits(), self.period_s)
        self.stop_reason: str | None = None
        self._k = -1  # the last cycle received
        self.cycles_missing = 0  # cycles between received ones that never arrived intact
        self._values: dict = {}
        # what was sent, as the plant decoded it: the plant's echo names one of these
        self._sent = CommandRing(self.cmd_names,
                                 self.codec.quantize_command(_initial_command(config)))
        #: N, the cycles of the run (duration x rate): y(t_N) is the last measurement.
        self.n_cycles = run_cycle_count(config)
        #: The plant reported SAFE_ZERO, SAFE_HOLD or FAULT (``stop_reason`` says which, when).
        self.plant_went_safe = False
        self._ready_at = 0.0  # monotonic time of the next READY announcement [s]
        #: The compiled cycle (:mod:`bridge.protocols.smc_dbc.cycle_kernel`), None: Python's.
        self.kernel: CycleKernel | None = None
        self.controller_path = "python: not compiled (compile_cycle not called)"
        self._held: list[RawFrame] = []  # frames of a datagram after its measurement
        self._serving = False
        #: Measurements taken on the compiled path: by the kernel, and by the Python path.
        self.path_cycles = {"kernel": 0, "python": 0}

    # -- the compiled cycle ----------------------------------------------------------------
    def compile_cycle(self, controller, scenario) -> bool:
        """Serve the cycles with the compiled kernel where it can (after :meth:`open`);
        otherwise say once why not (stderr, ``controller_path`` in the stats). True: compiled."""
        mode = self.config.timing.controller_cycle
        why = "no scenario" if scenario is None else why_python(self, controller, mode)
        if why is None:
            try:
                self.kernel = CycleKernel(self, controller, scenario)
            except NotCompiled as exc:
                why = str(exc)
        if why is not None:
            self.controller_path = f"python: {why}"
            print(f"smc-hil: controller: cycle in Python: {why}", file=sys.stderr)
            return False
        self.controller_path = "compiled"
        self.kernel.from_python(self)
        self._cycle = KernelCycle()
        return True

    def set_serving(self, on: bool) -> None:
        """Whether the kernel steps the law and sends at once on a measurement (the
        controller RUNNING) or decodes only (it reports RUNNING first, then
        :meth:`serve_compiled`)."""
        if on != self._serving:
            self._serving = on
            self.kernel.cyc.serving = int(on)

    def serve_compiled(self, cycle) -> None:
        """The law, the command and the row of a cycle the kernel did not serve."""
        kern = self.kernel
        if cycle.meas is not None:  # decoded by the Python path
            kern.set_inputs(cycle.meas)
        kern.cyc.k = cycle.k
        if kern.serve(kern.ref) != 0:
            raise RuntimeError(f"compiled cycle: the law refused cycle {cycle.k}: {kern.law_message()}")
        kern.send()

    def _wait_compiled(self, timeout_s: float):
        """:meth:`wait_cycle` on the compiled path: each datagram into the kernel; what it
        does not take goes through the Python path (:meth:`_slow`)."""
        if self.stop_reason is not None or self._k >= self.n_cycles:
            raise PlantFinished(max(self._k, 0))
        if self._held:
            cycle = self._slow(self._take_held)
            if cycle is not None:
                return cycle
        kern, ref, rx, fd = self.kernel, self.kernel.ref, self.kernel.rx, self.kernel.fd
        deadline = time.monotonic() + timeout_s
        while True:
            k = kern.wait(ref, fd, self._wait_s(deadline))  # wait, receive, take: one C call
            if k >= 0:
                self.cycles_missing += k - self._k - 1
                self._k, cycle = k, self._cycle
                self.path_cycles["kernel"] += 1
                cycle.k, cycle.t_s, cycle.served = k, cycle_time_s(k, self.period_s), self._serving
                if self._serving:
                    kern.send()
                return cycle
            if k == NONE:
                continue
            if k == TIMEOUT:
                if self._wait_on(deadline):
                    continue
                return None
            if k == RECV_FAILED:
                raise TransportIOError(f"compiled cycle: receive failed: {os.strerror(kern.cyc.error)}")
            if k == LAW_FAILED:
                raise RuntimeError(f"compiled cycle: the law refused a step: {kern.law_message()}")
            size = kern.cyc.rx_size
            cycle = self._slow(functools.partial(kern.bus.raw_frames_in, rx, size), size,
                               kern.holds_pdu(size))
            if cycle is not None:
                return cycle

    def _take_held(self) -> list[RawFrame]:
        frames, self._held = self._held, []
        return frames

    def _slow(self, frames_of, size: int = 0, pdu: bool = True):
        """Frames through the Python path (:meth:`_on_frame`), the kernel's state copied
        into it before and back after (``pdu`` False: a datagram without a PDU frame, only the
        sequence); the frames after a measurement wait in ``_held``."""
        kern = self.kernel
        kern.to_python(self, pdu)
        cycle = None
        try:
            frames = frames_of()
            for i, frame in enumerate(frames):
                cycle = self._on_frame(frame)
                if cycle is not None:
                    self._held = frames[i + 1:]
                    self.path_cycles["python"] += 1
                    return cycle
            return None
        finally:
            kern.from_python(self, size if cycle is not None else 0, pdu)

    def open(self) -> None:
        self.transport = open_side(self.config.bus, self.config.faults, "controller")
        self.frames = raw_path(self.transport)
        self._reader = FrameReader(self.frames)  # a classic PDU's two frames in one receive

    def wait_cycle(self, timeout_s: float) -> Cycle | None:
        if self.kernel is not None:
            return self._wait_compiled(timeout_s)
        if self.stop_reason is not None or self._k >= self.n_cycles:
            raise PlantFinished(max(self._k, 0))
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._reader.next(self._wait_s(deadline))
            if msg is None:
                if self._wait_on(deadline):
                    continue
                return None
            cycle = self._on_frame(msg)
            if cycle is not None:
                return cycle

    def _wait_s(self, deadline: float) -> float:
        """How long the next receive may wait [s]: to ``deadline`` (monotonic), and during the
        start handshake to the next READY, which is sent here when it is due (READY until the
        first measurement)."""
        now = time.monotonic()
        remaining = deadline - now
        if self._k < 0:
            if now >= self._ready_at:
                self.report("READY", 0)
                self._ready_at = now + READY_REPEAT_S
            remaining = min(remaining, self._ready_at - now)
        return max(remaining, 0.0)

    def _wait_on(self, deadline: float) -> bool:
        """A receive came back empty: True if only the next READY was due (wait on), False at
        ``deadline``; :class:`PlantFinished` when every planned cycle ran and y(t_N) never came."""
        if time.monotonic() < deadline:
            return True
        if self._k == self.n_cycles - 1:
            raise PlantFinished(self.n_cycles)
        return False

    def _on_frame(self, msg: RawFrame) -> Cycle | None:
        # Realtime: the plant skips cycles it missed, so the counter may jump ahead (any after
        # the last is accepted; repeated and stale ones are still rejected).
        # Lockstep: the next cycle must come next (a frame ahead of it is out of sequence).
        newest = expected = None
        if msg.arbitration_id == self.pdu_id:
            if self.realtime:
                newest = self.codec.counter_of(msg)
            else:
                expected = self._lockstep_expected(self.codec.counter_of(msg))
        values = self._values
        name = self.codec.decode_raw_into(msg.arbitration_id, msg.data, values, expected, newest)
        if name == self.pdu:
            return self._on_measurement(values, self.codec.counter_of(msg))
        if name == cc.PLANT_STATUS:
            return self._on_status(values)
        return None

    def _lockstep_expected(self, counter: int) -> int:
        """The counter a lockstep PDU must carry (:func:`bridge.core.cycle.lockstep_expected`)."""
        return lockstep_expected(self._k, self.codec.receiver.last.get(self.pdu_id), counter)

    def _on_measurement(self, values: dict, counter: int) -> Cycle:
        k = unwrap_next(counter, self._k)
        self.cycles_missing += k - self._k - 1
        self._k = k
        meas = {n: float(values[n]) for n in self._carried}
        if self.echoed:
            acted = self._sent.acted(self.codec.echo_name(values[cc.ECHO_CODE]),
                                     int(values[cc.ECHO_COUNTER]))
            meas.update({n: acted[n] for n in self.echoed})
        reason = self.safety.check_measurement(meas) if self.safety.limits else None  # none: no call
        if reason is not None:
            self._halt(reason)
            raise PlantFinished(k)
        return Cycle(k, cycle_time_s(k, self.period_s), meas, time.perf_counter_ns())

    def _on_status(self, values: dict) -> None:
        state = self.codec.state_name(cc.PLANT_STATUS, values["state"])
        k = int(values["cycle_index"])
        self.plant_states.append((state, k))
        if state in PLANT_SAFE_STATES:  # the plant no longer applies our commands: stop
            self.plant_went_safe = True
            self.stop_reason = self.stop_reason or f"the plant reported {state} at cycle {k}"
            raise PlantFinished(k)
        if state == "FINISHED":
            raise PlantFinished(k)
        return None

    def send_command(self, k: int, cmd: Mapping[str, float]) -> None:
        if self.stop_reason is not None:
            return
        reason = self.safety.check_command(cmd) if self.safety.limits else None  # none: no call
        if reason is not None:
            self._halt(reason)
            return
        msg = self.codec.encode_into(cc.COMMAND, cmd, counter=k)
        if self.echoed:  # kept only for a measured command's echo (u2 of the adaptive law)
            self.codec.fast[msg.arbitration_id].decode_into(msg.data, self._sent.slot(k))
        self._send(msg)

    def _send(self, msg) -> None:
        """A frame of the codec's reused Message, by its bytes (the raw path)."""
        self.frames.send_raw(msg.arbitration_id, msg.data, is_fd=msg.is_fd, is_extended_id=False,
                             bitrate_switch=msg.bitrate_switch)

    def _halt(self, reason: str) -> None:
        """Stop commanding for good and tell the plant (it latches SAFE_ZERO)."""
        self.stop_reason = reason
        self.report("SAFE_STOP", max(self._k, 0))

    def report(self, state: str, k: int) -> None:
        self._send(self.codec.encode_into(cc.CTRL_STATUS, {
            "state": self.codec.state_code(cc.CTRL_STATUS, state), "cycle_index": k}))

    def safe_stop(self, reason: str) -> None:
        # The plant's command watchdog makes it safe; we only announce that we stopped.
        self.report("HOLD", max(self._k, 0))

    def stats(self) -> dict:
        if self.kernel is not None:
            self.kernel.take_clamps(self.codec.clamps)
        rejected = self.codec.rejected()
        rejected["unknown"] += skipped_frames(self.frames)  # error/remote frames the path skipped
        return {"frames_rejected": rejected, "clamps": dict(self.codec.clamps),
                "stop_reason": self.stop_reason,
                "incomplete_cycles": self.codec.incomplete_pdus,
                "cycles_missing": self.cycles_missing, "faults": fault_stats(self.transport),
                "plant_states": [list(s) for s in self.plant_states],
                "controller_path": self.controller_path,
                "controller_path_cycles": self.path_cycles if self.kernel is not None else None}

    def close(self) -> None:
        if self.kernel is not None:
            self.kernel.close()
        if self.transport is not None:
            self.transport.close()


def _initial_command(config: RunConfig) -> dict[str, float]:
    """u(0) of the run's controller: the link is built from the config alone
    (``make_plant_link``): run.toml's [interface], else the scenario's controller."""

    return dict(run_interface(config).initial_command)
