"""``smc-hil controller --config FILE``: run a controller of ``controller/`` unchanged on a bus.

Each cycle: :meth:`PlantLink.wait_cycle` gives y(t_k); ``controller.step(t_k, y, dt)`` gives
u_k; :meth:`PlantLink.send_command` sends it. The plant side sets the pace (SYNC frames), in
lockstep and in realtime alike, so this loop never sleeps.

Measurement watchdog (the rule of :class:`bridge.core.cycle.Watchdog`, ``watchdog.
measurement_cycles``; a cycle without a measurement = ``timing.lockstep_timeout_s`` in lockstep,
one period in realtime): when it trips the controller stops commanding, calls
``controller.hold()`` (integrators frozen), reports HOLD, and resumes if measurements come back.
After as many cycles again (realtime: at least REALTIME_GIVE_UP_S) it gives up (exit status 3).

Safety: the link applies the one :class:`bridge.core.safety.SafetyMonitor` of ``[safety]`` (every
protocol); when the link stopped the run by itself (a limit, a drive fault, a quick stop) the
controller ends in SAFE_STOP and exits 4 (:mod:`smc_hil.exit_codes`), ``stop_reason`` in
controller_stats.json.

controller.csv: ``k, t``, the measurement as received (``<name>_meas``, e.g. ``u2_meas``: the
plant's echo of the u2 that acted over [t_k-1, t_k)), the command sent (``<name>_cmd``) and the
controller's signals -- distinct names, so a measured value never shadows a commanded one.
"""

from __future__ import annotations

import argparse
import enum
import sys
import time
from pathlib import Path

import numpy as np

from bridge.can.bus_faults import attach_fault_log
from bridge.can.transport import BUS_LOST_ERRORS
from bridge.config.controller_choice import close_controller, make_run_controller
from bridge.config.hil_config import add_run_arguments, load_run
from bridge.config.protocols import make_plant_link
from bridge.config.run_config import RunConfig
from bridge.core.cycle import Watchdog
from bridge.core.cycle_engine import CycleEngine, RowRing, apply_settings
from bridge.core.lifecycle import DurationLog, EventLog, Lifecycle, RowLog, StopFlag, percentiles_us, write_json
from bridge.core.link import PlantFinished, PlantLink
from bridge.core.outcome import judge
from smc_hil import exit_codes
from smc_hil.paths import prepare_out_dir

#: Time the controller waits for the very first cycle (plant FMU start-up, slow VMs) [s].
FIRST_CYCLE_TIMEOUT_S = 60.0
#: Realtime: silence this long ends the run even if 2 * measurement_cycles is shorter [s]
#: (scheduler hiccups of several ms happen on shared machines; HOLD covers them).
REALTIME_GIVE_UP_S = 1.0


class ControllerState(enum.Enum):
    INIT = 0
    RUNNING = 1
    HOLD = 2
    FINISHED = 3
    FAULT = 4
    SAFE_STOP = 5


C = ControllerState
TRANSITIONS = {
    C.INIT: {C.RUNNING, C.HOLD, C.FINISHED, C.FAULT, C.SAFE_STOP},
    C.RUNNING: {C.HOLD, C.FINISHED, C.FAULT, C.SAFE_STOP},
    C.HOLD: {C.RUNNING, C.FINISHED, C.FAULT, C.SAFE_STOP},
    C.SAFE_STOP: {C.FAULT},
    C.FINISHED: set(),
    C.FAULT: set(),
}


class ControllerLoop:
    """The controller side of one run.

    Parameters
    ----------
    cfg : resolved HIL config
    controller : a controller object (docs/interfaces.md, "Controllers")
    link : an opened :class:`bridge.protocols.smc_dbc.link.PlantLink`
    out_dir : where controller.csv, controller_events.jsonl and controller_stats.json go
    """

    def __init__(self, cfg: RunConfig | dict, controller, link: PlantLink, out_dir: Path,
                 scenario=None) -> None:
        self.config, self.ctrl, self.link = RunConfig.of(cfg), controller, link
        self.scenario = scenario  # for the goals of judged(); None: not judged
        self.timing = self.config.timing
        self.period_s = self.timing.period_s
        self.realtime = self.timing.realtime
        self.watchdog = Watchdog(self.config.watchdog.measurement_cycles)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.out_dir = out_dir
        self.events = EventLog(out_dir / "controller_events.jsonl")
        self.state = Lifecycle(TRANSITIONS, C.INIT, self.events)
        attach_fault_log(getattr(link, "transport", None), self.events.event)  # [faults]
        self.rows: RowLog | RowRing | None = None
        self._row_names: tuple[tuple[str, ...], ...] = ((), (), ())  # meas, cmd, signals
        self.compute_ns = DurationLog()  # [ns]; constant memory over hours of cycles
        self.cycle_cpu_ns = DurationLog()  # CPU of a whole cycle: receive, decode, law, encode, send
        self.cycles = 0
        self.k = 0
        self.stop = StopFlag()
        self.engine: CycleEngine | None = None
        # the compiled cycle (bridge/protocols/smc_dbc/cycle_kernel.py): receive, decode, the C
        # law, encode and send in one C call; False: this loop steps ``controller`` itself
        compile_cycle = getattr(link, "compile_cycle", None)
        self.compiled = bool(compile_cycle and compile_cycle(controller, scenario))

    def cycle_timeout_s(self) -> float:
        if self.state.state is C.INIT:
            return FIRST_CYCLE_TIMEOUT_S
        return self.period_s if self.realtime else self.timing.lockstep_timeout_s

    def give_up_cycles(self, limit: int) -> int:
        if not self.realtime:
            return 2 * limit
        return max(2 * limit, round(REALTIME_GIVE_UP_S / self.period_s))

    def run(self) -> int:
        """Serve cycles until the plant finishes; returns the exit status."""
        status = 0
        if self.realtime:  # paced by the plant's frames; the engine gives the process its
            # realtime settings and keeps the collector out of the cycle
            apply_settings(self.timing.realtime_settings(), self.events.event)
            self.engine = self.timing.cycle_engine(1)
            self.engine.start()
        self.events.event("ready")  # bus open: `hil` starts the plant only after this line
        give_up = self.give_up_cycles(self.watchdog.limit_cycles)
        try:
            # one CPU-clock reading per cycle (a system call): the end of a cycle is the start
            # of the next one's wait
            cpu0 = time.thread_time_ns()
            while not self.stop:
                try:
                    cycle = self.link.wait_cycle(self.cycle_timeout_s())
                except PlantFinished:
                    break
                if cycle is None:
                    if self.watchdog.miss():
                        self.hold(self.watchdog.missed)
                    if self.watchdog.missed >= give_up:
                        self.events.event("gave_up", k=self.k, silent_cycles=self.watchdog.missed)
                        status = 3
                        break
                    cpu0 = time.thread_time_ns()
                    continue
                self.watchdog.valid()
                self.serve(cycle)
                cpu1 = time.thread_time_ns()
                self.cycle_cpu_ns.append(cpu1 - cpu0)
                cpu0 = cpu1
            reason = getattr(self.link, "stop_reason", None)
            if reason is not None and getattr(self.link, "plant_went_safe", False):
                self.ctrl.hold()  # the plant no longer applies commands: hold, command nothing
                self.state.to(C.HOLD, k=self.k, reason=reason)
            elif reason is not None:
                self.state.to(C.SAFE_STOP, k=self.k, reason=reason)
            if reason is not None:
                status = exit_codes.WENT_SAFE
                print(f"smc-hil: controller: went safe: {reason}", file=sys.stderr)
            else:
                self.state.to(C.FINISHED, k=self.k, stopped_by=self.stop.reason)
        except BUS_LOST_ERRORS as exc:  # also the raw errors of a canopen network's bus
            status = self.bus_lost(exc)
        except Exception as exc:
            self.state.to(C.FAULT, k=self.k, error=repr(exc))
            raise
        finally:
            if self.engine is not None:
                self.engine.stop()
            self._report_quietly()
            self.finish()
        return self.judged(status)

    def judged(self, status: int) -> int:
        """On a link that accounts its own realtime deadlines (``deadlines()``: the cia402
        master's SYNCs) the exit status follows `hil`'s table (:func:`bridge.core.outcome.judge`):
        went safe, incomplete, missed deadlines, then the scenario's goals on what the
        controller measured (``<name>_meas`` against its references); one line says why."""
        deadlines = getattr(self.link, "deadlines", None)
        if deadlines is None or self.scenario is None or status != exit_codes.OK:
            return status
        out = judge(measured_series(self.out_dir / "controller.csv"), self.scenario,
                    deadlines=deadlines(), max_miss_fraction=self.timing.max_miss_fraction)
        if out.code != exit_codes.OK:
            print(out.line("controller"), file=sys.stderr)
        return out.code

    def serve(self, cycle) -> None:
        if self.state.state is not C.RUNNING:
            self.state.to(C.RUNNING, k=cycle.k)
            self.link.report("RUNNING", cycle.k)
        if self.compiled:
            self.serve_compiled(cycle)
        else:
            t0 = time.perf_counter_ns()
            cmd = self.ctrl.step(cycle.t_s, cycle.meas, self.period_s)
            self.link.send_command(cycle.k, cmd)
            self.compute_ns.append(time.perf_counter_ns() - t0)
            self.log_row(cycle, cmd, self.ctrl.signals())
        if self.engine is not None:
            self.engine.slack(self.rows)
        self.k, self.cycles = cycle.k, self.cycles + 1

    def serve_compiled(self, cycle) -> None:
        """The law, command and row of a cycle of the compiled kernel: served in the receive
        already (``cycle.served``), else served now; its row is the kernel's (the columns of
        :meth:`log_row`)."""
        if not getattr(cycle, "served", False):  # a Cycle of the Python path has none
            t0 = time.perf_counter_ns()
            self.link.serve_compiled(cycle)
            self.compute_ns.append(time.perf_counter_ns() - t0)
            self.link.set_serving(True)
        row = self.link.kernel.row
        if self.rows is not None and self.realtime:
            self.rows.row_values(row)
        else:
            values = dict(zip(self.link.kernel.columns, [cycle.k, cycle.t_s, *row[2:].tolist()]))
            if self.rows is None:
                self.rows = self._open_rows(values)
            self.rows.row(values)

    def log_row(self, cycle, cmd: dict, signals: dict) -> None:
        """One controller.csv row: ``k, t``, ``<name>_meas``, ``<name>_cmd``, the signals.
        The first row names the columns; realtime rows after it are stored by those names in
        column order (no per-cycle dict of formatted names; a name gone is written empty)."""
        if self.rows is not None and self.realtime:
            meas, cmds, sigs = self._row_names
            self.rows.row_values([cycle.k, cycle.t_s, *map(cycle.meas.get, meas),
                                  *map(cmd.get, cmds), *map(signals.get, sigs)])
            return
        row = {"k": cycle.k, "t": cycle.t_s, **{f"{n}_meas": v for n, v in cycle.meas.items()},
               **{f"{n}_cmd": v for n, v in cmd.items()}, **signals}
        if self.rows is None:
            self._row_names = (tuple(cycle.meas), tuple(cmd), tuple(signals))
            self.rows = self._open_rows(row)
        self.rows.row(row)

    def _open_rows(self, first: dict):
        """controller.csv, its columns named by the ``first`` row: realtime rows stored in the
        cycle and written in its slack (:class:`RowRing`), lockstep rows written at once."""
        return (RowRing if self.realtime else RowLog)(self.out_dir / "controller.csv", first)

    def hold(self, silent: int) -> None:
        self.ctrl.hold()
        if self.compiled:  # the next measurement is served after HOLD -> RUNNING is reported
            self.link.set_serving(False)
        self.state.to(C.HOLD, k=self.k, reason=f"no measurement for {silent} cycles")
        self.link.safe_stop("measurements lost")

    def bus_lost(self, exc: BaseException) -> int:
        """The bus failed (the embedded server died, the interface went away): hold the
        integrators at once, as after lost measurements, and end the run (no frame can go out)."""
        self.ctrl.hold()
        self.state.to(C.HOLD, k=self.k, reason=f"bus lost: {type(exc).__name__}: {exc}")
        self.state.to(C.FINISHED, k=self.k, reason="bus lost")
        return exit_codes.INCOMPLETE

    def _report_quietly(self) -> None:
        try:
            self.link.report(self.state.state.name, self.k)
        except Exception as exc:  # the bus may be gone with the plant; the log says so
            self.events.event("report_failed", error=repr(exc))

    def finish(self) -> None:
        if self.rows:
            self.rows.close()  # first: a realtime ring drains its last rows
        write_json(self.out_dir / "controller_stats.json", {
            "cycles": self.cycles, "last_k": self.k, "final_state": self.state.state.name,
            "compute": percentiles_us(self.compute_ns),
            "cycle_cpu": percentiles_us(self.cycle_cpu_ns), "stopped_by": self.stop.reason,
            "stop_reason": getattr(self.link, "stop_reason", None), **self.link.stats()})
        self.events.close()


def measured_series(path: Path) -> dict:
    """controller.csv as the series the goals read: ``time``, each ``<name>_meas`` as
    ``<name>`` and the controller's signals (references) as they are."""
    if not path.is_file():
        return {}
    data = np.genfromtxt(path, delimiter=",", names=True)
    if data.size < 2:
        return {}
    series = {"time": data["t"]}
    for name in data.dtype.names:
        if not name.endswith("_cmd") and name not in ("k", "t"):
            series[name.removesuffix("_meas")] = data[name]
    return series


EPILOG = """\
any hil_configs/*.toml: bus.protocol smc-dbc faces `smc-hil plant`, cia402 faces CiA 402 drives
(real ones: hil_configs/examples/*.toml, docs/deploying.md; simulated: `smc-hil cia402-sim`).
examples:
  smc-hil controller --config hil_configs/vcan.toml --out runs/c
  smc-hil controller --config hil_configs/examples/can0.toml --set cia402.dry_run=true --out runs/dry
writes DIR/controller.csv (k, t, measurement, command, signals), DIR/controller_events.jsonl and
DIR/controller_stats.json (compute time, final state, stop reason; cia402: drive states, EMCY).
Exit 3 if the measurements stopped for good, 4 if a safety limit or the drives stopped the run;
cia402 follows hil's whole table (smc_hil/exit_codes.py): also 5 realtime SYNC deadlines missed
beyond timing.max_miss_fraction, 6 the scenario's goals not met by the measured q1, lambda.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    add_run_arguments(parser, "folder for controller.csv and logs", "runs/controller")


def run(args: argparse.Namespace) -> int:

    cfg, scenario = load_run(args)
    config = RunConfig.of(cfg)
    ctrl = make_run_controller(cfg, scenario)  # Python's, or the C FMU's with [controller] fmu
    try:
        link = make_plant_link(config, ctrl.measurement_names, ctrl.command_names)
        link.open()
        try:
            return ControllerLoop(config, ctrl, link, prepare_out_dir(args.out), scenario).run()
        finally:
            link.close()
    finally:
        close_controller(ctrl)
