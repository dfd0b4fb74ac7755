"""``smc-hil hil [--config FILE] --out DIR``: plant and controller as separate OS processes on CAN.

Life cycle (:class:`HilState`): start the transport's helper (embedded: the python-can-remote
server on a free loopback port), open a monitor bus that writes the CAN trace (DIR/trace.blf or
.asc) and drives the progress bar from the protocol's cycle frames (the protocol's
:class:`RunView`, third entry of ``PROTOCOLS``), start the controller, wait until its bus
is open, start the plant-side process of ``bus.protocol``, wait for both, then collect
DIR/result.csv (merged by the same RunView), DIR/metrics.json and DIR/figures/. SIGTERM / Ctrl-C:
both children get SIGTERM,
finish their current cycle, write their logs and stats; the trace is flushed; results are
collected from what was run.
"""

from __future__ import annotations

import argparse
import csv
import enum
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

from bridge.analysis.monitor import MonitorChild
from bridge.analysis.results import write_results
from bridge.can.bus_config import BusConfig
from bridge.can.drain import DrainedBus
from bridge.can.transport import EmbeddedServer, open_transport
from bridge.config.hil_config import (
    add_run_arguments,
    child_args,
    config_index,
    cycle_count,
    derive_interface,
    load_run,
    run_interface,
    run_scenario,
)
from bridge.config.protocols import PROTOCOLS, part
from bridge.config.run_config import ControllerInterface, RunConfig, write_run_files
from bridge.config.scenario import conditions_summary
from bridge.core.cycle import cycle_time_s
from bridge.core.cycle_engine import set_realtime_priority
from bridge.core.lifecycle import write_json
from bridge.core.outcome import Deadlines, judge
from bridge.plant.fmu_plant import sweep_orphans
from bridge.plant.plant_map import check_plant
from smc_hil import exit_codes
from smc_hil.cli import COMMANDS
from smc_hil.errors import UserError
from smc_hil.paths import prepare_out_dir

#: The controller must open its bus within this time [s] (imports, slow VMs).
CHILD_READY_TIMEOUT_S = 300.0
#: After SIGTERM a child gets this long to flush before it is killed [s].
CHILD_STOP_TIMEOUT_S = 15.0
#: Poll period of the main loop (progress bar, child status) [s].
POLL_S = 0.1
#: The trace is flushed to the OS this often when ``trace.flush_s`` is absent [s].
TRACE_FLUSH_S = 0.5
#: A side that survives a dead one gets its watchdog's time plus this (a loaded machine) to
#: reach its safe state before it is stopped [s]; a side already safe is stopped at once.
SURVIVOR_MARGIN_S = 5.0
#: Role of the embedded bus's server among the processes ``hil`` watches (its log: DIR/<role>.log).
SERVER_ROLE = "can_server"
#: Life-cycle states in which a side has reached its safe state (plant: u = 0 or held; the
#: controller: integrators held, no commands; the CiA 402 master: drives quick-stopped).
SAFE_STATES = ("SAFE_ZERO", "SAFE_HOLD", "HOLD", "SAFE_STOP")


class HilState(enum.Enum):
    INIT = 0
    STARTING = 1
    RUNNING = 2
    STOPPING = 3
    COLLECTING = 4
    DONE = 5


def subcommand_of(module: str) -> str:
    """The ``smc-hil`` subcommand implemented by ``module`` (from the CLI table)."""
    for name, (mod, _help) in COMMANDS.items():
        if mod == module:
            return name
    raise UserError(f"plant-side module {module} is not a registered smc-hil subcommand")


class RunView(Protocol):
    """What ``hil`` knows of one protocol (third entry of ``PROTOCOLS``, built from the config).

    ``k`` is the latest plant cycle seen on the bus (progress bar), updated by ``on_frame``;
    ``series`` merges the children's logs into simulate's series: one row per plant sample t_k
    the controller answered, plant outputs at t_k, the command u_k that acted over
    [t_k, t_k+1) and the controller's signals.
    """

    k: int

    def on_frame(self, msg: can.Message) -> None: ...

    def series(self, plant_rows: list[dict], ctrl_rows: list[dict],
               dt: float) -> dict[str, np.ndarray]: ...

    def report(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        """Protocol-specific keys for metrics.json (e.g. why the drives stopped)."""

    def refusal(self) -> str | None:
        """Why ``hil`` cannot run this config (None: it can)."""

    def watchdog_budget_s(self) -> float:
        """The protocol's own watchdog times beyond the [watchdog] cycles [s]."""

    def control_cycles(self, plant_stats: dict, ctrl_stats: dict) -> int:
        """The run's control cycles, as the protocol's cycle master counted them."""

    def deadline_sides(self, plant_stats: dict, ctrl_stats: dict) -> tuple[dict, dict]:
        """({side: deadline misses}, {side: cycles}) of a realtime run."""

    def timing(self, plant_stats: dict, ctrl_stats: dict) -> dict:
        """Protocol keys of metrics.json's ``timing``."""

    def bus_load_line(self) -> str:
        """``check-config``'s line on the load of one cycle; raises ConfigError for a realtime
        config whose frames do not fit one period."""


def run_view(cfg: RunConfig | dict) -> RunView:
    """The RunView of ``bus.protocol`` (bridge/config/protocols.py)."""
    run = RunConfig.of(cfg)
    return part(run.protocol, "run_view")(run)




class TraceMonitor(can.Listener):
    """Receives every frame: writes the trace, passes it to the protocol's view (cycle index).

    Whole objects reach the file at least every ``flush_s`` [s] of traffic, so a trace cut short
    (``hil`` killed) stays readable up to its last flush: python-can's BLFWriter writes a
    container only when 128 KiB are buffered (about 0.9 s of a 1 kHz smc-dbc bus) and at stop,
    and has no public flush.
    """

    def __init__(self, path: Path, view: RunView, flush_s: float = TRACE_FLUSH_S) -> None:
        self.writer = can.Logger(str(path))
        self.view = view
        self.frames = 0
        self.flush_ns = round(flush_s * 1e9)
        self.error: str | None = None  # why the bus stopped delivering frames, if it did
        self.flush()  # the file header on disk at once

    def flush(self) -> None:
        """The buffered frames to the OS as whole objects (BLF: one closed container)."""
        getattr(self.writer, "_flush", lambda: None)()
        self.writer.file.flush()
        self._flushed_ns = time.monotonic_ns()

    def on_error(self, exc: Exception) -> None:
        """The bus failed (the embedded server died): the notifier stops; the run says why."""
        self.error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"

    @property
    def last_k(self) -> int:
        return self.view.k

    def on_message_received(self, msg: can.Message) -> None:
        self.writer(msg)
        self.frames += 1
        self.view.on_frame(msg)
        if time.monotonic_ns() - self._flushed_ns >= self.flush_ns:
            self.flush()

    def stop(self) -> None:
        self.writer.stop()


class HilRun:
    """One HIL run into ``out``; :meth:`run` returns the exit status."""

    def __init__(self, cfg: RunConfig | dict, out: Path, n_cycles: int,
                 metadata: dict | None = None, monitor: bool = False, scenario=None,
                 interface: ControllerInterface | None = None) -> None:
        self.config, self.out, self.n_cycles = RunConfig.of(cfg), out, n_cycles
        self.scenario = scenario if scenario is not None else run_scenario(self.config)
        self.interface = interface or run_interface(self.config, self.scenario)
        self.run_toml: Path | None = None  # DIR/run.toml, every child's one config file
        self.metadata = metadata or {}
        self.state = HilState.INIT
        self.children: dict[str, subprocess.Popen] = {}
        self.stopped: set[str] = set()  # roles _stop_children ended (report_failures skips them)
        self.server: EmbeddedServer | None = None
        self.signalled: str | None = None
        self.bus_cycles: int | None = None
        self.monitor, self.monitor_child = monitor, None  # bridge.analysis.monitor.MonitorChild

    def _on_signal(self, signum, _frame) -> None:
        self.signalled = signal.Signals(signum).name

    def run(self) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            self.state = HilState.STARTING
            if self.config.transport == "embedded":
                self.server = EmbeddedServer.for_bus(self.config.bus, self.out / "can_server.log")
                self.server.start()
                # the unix bus's channel: its directory
                self.config = self.config.joined(self.server.port, self.server.channel)
                if self.config.timing.realtime and self.server.proc:  # before any client
                    # connects (the unix bus has a process only with emulate_timing)
                    set_realtime_priority(self.config.timing.realtime_priority,
                                          self.server.proc.pid)
            # the exact config of the run, once the bus is known: what each child is handed
            self.run_toml = write_run_files(self.config, self.scenario, self.interface,
                                            self.out)
            if self.monitor:  # its own process, a passive listener: `smc-hil monitor`
                self.monitor_child = MonitorChild.start(self.run_toml, self.out)
                print(f"smc-hil: hil: live monitor at {self.monitor_child.url}", file=sys.stderr)
            status = self._run_with_monitor()
        finally:
            self._stop_children()
            if self.monitor_child:
                self.monitor_child.stop()
            if self.server:
                self.server.stop()
            for s, handler in old.items():
                signal.signal(s, handler)
            _remove_orphan_fmus()
        self.state = HilState.COLLECTING
        metrics = collect(self.out, self.config, self.bus_cycles, self.metadata, self.scenario)
        self.state = HilState.DONE
        if self.signalled:
            return 128 + signal.Signals[self.signalled].value
        return exit_codes.worst(status, metrics["outcome"]["exit_code"])

    def _run_with_monitor(self) -> int:
        config = self.config
        monitor = TraceMonitor(self.out / f"trace.{config.trace.format}", run_view(config),
                               config.trace.flush_s)
        bus = open_transport(config.bus)
        # the unix bus's node holds 10 datagrams: its relay process takes them off (in realtime
        # once a period, at the loops' priority), the writer reads them from its buffer
        drained = DrainedBus(bus.bus, config.trace.buffer_frames, *config.timing.passive_reader())
        notifier = can.Notifier(drained, [monitor], timeout=0.1)
        try:
            self._start("controller", "bridge.hil.controller_process")
            self._wait_ready()
            self._start("plant", PROTOCOLS[config.protocol].plant_process)
            self.state = HilState.RUNNING
            return self._watch(monitor)
        finally:
            self._stop_children()
            if self.server:
                self.server.finish()  # the unix bus's wire delivers what it holds
            wait_until_quiet(monitor)  # the last frames reach the trace's node
            drained.finish()  # ... and the trace: the relay delivers what it holds
            drained.wait_done()
            notifier.stop()  # also stops (flushes) the trace writer
            drained.shutdown()
            write_trace_stats(self.out, monitor.frames, drained)
            bus.close()
            self.bus_cycles = monitor.last_k

    def _start(self, role: str, module: str) -> None:
        cmd = [sys.executable, "-m", "smc_hil.cli", subcommand_of(module), *child_args(self.run_toml),
               "--out", str(self.out)]
        with open(self.out / f"{role}.log", "wb") as log:
            self.children[role] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                                   stdin=subprocess.DEVNULL)

    def _wait_ready(self) -> None:
        events = self.out / "controller_events.jsonl"
        deadline = time.monotonic() + CHILD_READY_TIMEOUT_S
        while time.monotonic() < deadline and not self.signalled:
            if events.is_file() and '"ready"' in events.read_text():
                return
            if self.children["controller"].poll() is not None:
                raise UserError(f"controller exited early, see {self.out / 'controller.log'}")
            time.sleep(0.02)
        if not self.signalled:
            raise UserError(f"controller not ready within {CHILD_READY_TIMEOUT_S} s")

    def _watch(self, monitor: TraceMonitor) -> int:
        dt = self.config.timing.period_s
        total = cycle_time_s(self.n_cycles, dt)
        with tqdm(total=round(total, 6), unit="s sim", file=sys.stderr, leave=False,
                  bar_format="{l_bar}{bar}| {n:.3f}/{total:.3f} s simulated [{elapsed}]") as bar:
            while any(p.poll() is None for p in self.children.values()):
                failed = self._failed_child()
                if failed:  # the survivors' own watchdogs act first, then they are stopped
                    self._let_survivors_go_safe()
                if self.signalled or failed or self._ended_safe():
                    self._stop_children()  # a crashed side must not leave the other waiting
                    break
                simulated = round(min(cycle_time_s(monitor.last_k, dt), total), 6)
                if simulated > bar.n:  # one line that updates: nothing drawn while starting
                    bar.update(simulated - bar.n)
                time.sleep(POLL_S)
        codes = {r: p.wait() for r, p in self.children.items()}
        if self._server_died():
            codes[SERVER_ROLE] = self.server.proc.returncode
        (self.out / "exit_codes.json").write_text(json.dumps(codes) + "\n")
        (self.out / STOPPED_FILE).write_text(json.dumps(sorted(self.stopped)) + "\n")
        return exit_codes.worst(*codes.values(), *([exit_codes.FAILED] if self._server_died() else []))

    def _server_died(self) -> bool:
        """The embedded bus's server exited before ``hil`` stopped it (any status is a failure)."""
        return bool(self.server and self.server.proc and self.server.proc.poll() is not None)

    def _failed_child(self) -> str | None:
        """Role of a child that already exited with an error status, or of the embedded bus's
        server if it exited at all (a side that ended with an outcome -- went safe, incomplete --
        is not an error: the other side runs on)."""
        if self._server_died():
            return SERVER_ROLE
        return next((r for r, p in self.children.items()
                     if p.poll() not in (None, *exit_codes.OUTCOMES)), None)

    def _ended_safe(self) -> bool:
        """A side ended its run early (went safe, or lost the other side for good) and every side
        still running holds a safe state: nothing can happen any more, so the run ends now rather
        than at ``--duration`` (a soak that went safe after 16 s must not sit there for 30 min)."""
        early = any(p.poll() in (exit_codes.WENT_SAFE, exit_codes.INCOMPLETE)
                    for p in self.children.values())
        alive = [r for r, p in self.children.items() if p.poll() is None]
        return early and bool(alive) and all(
            safe_and_serving(self.out / f"{r}_events.jsonl") for r in alive)

    def _let_survivors_go_safe(self) -> None:
        """A process died: each side still running gets its watchdog's time
        (:func:`watchdog_grace_s`) to reach its safe state or end by itself."""
        deadline = time.monotonic() + watchdog_grace_s(self.config)
        while time.monotonic() < deadline and not self.signalled:
            alive = [r for r, p in self.children.items() if p.poll() is None]
            if all(safe_and_serving(self.out / f"{r}_events.jsonl") for r in alive):
                return  # (one that is finishing by itself is left to exit: no SIGTERM mid-exit)
            time.sleep(POLL_S)

    def _stop_children(self) -> None:
        """SIGTERM every child still running (SIGKILL after CHILD_STOP_TIMEOUT_S); they are
        recorded as stopped by ``hil``, so that a failure report names only the causes."""
        for role, proc in self.children.items():
            if proc.poll() is None:
                self.stopped.add(role)
                proc.terminate()
        for proc in self.children.values():
            try:
                proc.wait(CHILD_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def wait_until_quiet(monitor: TraceMonitor, quiet_s: float = POLL_S) -> None:
    """Return once the trace has received no frame for ``quiet_s`` [s] (the sides are gone)."""
    frames = -1
    while frames != monitor.frames:
        frames = monitor.frames
        time.sleep(quiet_s)


#: The trace node's counts (frames written, lost by the bus, dropped by a full buffer): DIR/<this>.
TRACE_STATS_FILE = "trace_stats.json"


def write_trace_stats(out: Path, frames: int, drained: DrainedBus) -> None:
    """DIR/trace_stats.json (metrics.json's ``timing.trace``), and one line on stderr if the
    trace missed frames: ``rx_lost``, the gaps in the senders' sequence numbers (a receive
    queue full: the relay was stalled; or the relay's buffer full), and ``buffer_dropped``, the
    frames the full buffer dropped (the writer fell behind; in ``rx_lost`` too unless no frame
    of their sender came after them)."""
    stats = {"frames": frames, "rx_lost": 0, "buffer_dropped": 0, **drained.stats()}
    write_json(out / TRACE_STATS_FILE, stats)
    if stats["rx_lost"] or stats["buffer_dropped"]:
        print(f"smc-hil: hil: the trace missed frames: {stats['rx_lost']} gaps in the senders' "
              f"sequences, {stats['buffer_dropped']} dropped by its full buffer of "
              f"{drained.max_frames} (DIR/{TRACE_STATS_FILE})", file=sys.stderr)


def watchdog_grace_s(cfg: RunConfig | dict) -> float:
    """Longest time a surviving side's watchdog may take to act [s]: its cycles times the wait
    per cycle (lockstep: ``lockstep_timeout_s``; realtime: one period), the protocol's own
    watchdogs (CiA 402: heartbeat and TPDO timeouts), plus :data:`SURVIVOR_MARGIN_S`."""
    run = RunConfig.of(cfg)
    t, w = run.timing, run.watchdog
    per_cycle = t.period_s if t.realtime else t.lockstep_timeout_s
    budget = max(w.command_cycles, w.measurement_cycles) * per_cycle
    return max(budget, run_view(run).watchdog_budget_s()) + SURVIVOR_MARGIN_S


def safe_and_serving(events: Path) -> bool:
    """True if a process's event log (``*_events.jsonl``) records a move to a safe state and
    the process has not ended its run (no FINISHED or FAULT after it)."""
    states = []
    if events.is_file():
        for line in events.read_text(errors="replace").splitlines():
            try:
                event = json.loads(line)
            except ValueError:  # the line being written
                continue
            if event.get("event") == "state":
                states.append(event.get("new"))
    return any(s in SAFE_STATES for s in states) and states[-1] not in ("FINISHED", "FAULT")


def _remove_orphan_fmus() -> None:
    """Unzipped FMUs of children that could not clean up (killed with SIGKILL)."""
    sweep_orphans()


# -- results ---------------------------------------------------------------------------------
def _read_rows(path: Path) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(fh)]


def collect(out: Path, cfg: RunConfig | dict, bus_cycles: int | None = None,
            run_metadata: dict | None = None, scenario=None) -> dict:
    """Write DIR/result.csv, DIR/metrics.json (simulate's keys plus ``timing``), DIR/figures/.

    The rows are merged by the protocol's :class:`RunView`; ``bus_cycles`` is the last plant
    cycle the monitor saw on the bus (what the progress bar showed), kept in ``timing``.
    """

    run = RunConfig.of(cfg)
    view = run_view(run)
    series = view.series(_read_rows(out / "plant.csv"), _read_rows(out / "controller.csv"),
                         run.timing.period_s)
    metadata = {**timing_metrics(out, run), "scenario": run.run.scenario,
                "config": run.source, "rate_hz": run.timing.rate_hz,
                # what `smc-hil report` needs to resolve the config again and decode the trace
                "config_overrides": run.overrides, "dbc": run.bus.dbc,
                **(run_metadata or {})}
    metadata["timing"]["bus_cycles"] = bus_cycles
    plant, ctrl = _stats(out / "plant_stats.json"), _stats(out / "controller_stats.json")
    metadata.update(view.report(plant, ctrl))
    metadata["outcome"] = run_outcome(series, run, plant, ctrl, metadata["timing"],
                                      scenario).as_dict()
    if "time" not in series:
        write_json(out / "metrics.json", metadata)
        return metadata
    return write_results(out, series, metadata, columns=["time"])


def run_outcome(series: dict, cfg: RunConfig | dict, plant: dict, ctrl: dict, timing: dict,
                scenario=None):
    """The run's :class:`bridge.core.outcome.RunOutcome` from the children's stats (both protocols)."""

    run = RunConfig.of(cfg)
    if scenario is None:
        scenario = run_scenario(run)
    safe = [f"{side}: {why}" for side, why in (("controller", ctrl.get("stop_reason")),
                                               ("plant", plant.get("safe_reason"))) if why]
    planned, ran = plant.get("cycles_planned"), plant.get("cycles")
    short = [f"plant ran {ran} of {planned} cycles"] if planned and ran != planned else []
    if ctrl.get("final_state") in ("FAULT", "HOLD"):
        short.append(f"controller ended {ctrl['final_state']}")
    deadlines = [Deadlines(side, n, timing["cycles_by_side"][side])
                 for side, n in timing["deadline_misses_by_side"].items()]
    allowed = run.timing.max_miss_fraction
    return judge(series, scenario, went_safe=safe, incomplete=short, deadlines=deadlines,
                 max_miss_fraction=allowed)


def _stats(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def timing_metrics(out: Path, cfg: RunConfig | dict) -> dict:
    """Timing and bus-integrity figures of the run (from the children's stats files)."""
    run = RunConfig.of(cfg)
    plant, ctrl = _stats(out / "plant_stats.json"), _stats(out / "controller_stats.json")
    rejected = {f"plant.{k}": v for k, v in plant.get("frames_rejected", {}).items()}
    rejected.update({f"controller.{k}": v for k, v in ctrl.get("frames_rejected", {}).items()})
    view = run_view(run)
    # lockstep has no deadlines; realtime: the protocol's cycle master(s)
    misses, cycles = view.deadline_sides(plant, ctrl) if run.timing.realtime else ({}, {})
    return {"timing": {
        "mode": run.timing.mode, "rate_hz": run.timing.rate_hz,
        "transport": run.transport, "protocol": run.protocol,
        "cycles": view.control_cycles(plant, ctrl), "cycles_planned": plant.get("cycles_planned"),
        "deadline_misses": sum(misses.values()),  # every side's late + skipped cycles
        "deadline_misses_by_side": misses, "cycles_by_side": cycles,
        "plant_cycle_accounting": plant.get("cycle_accounting"),
        "lateness_us": plant.get("lateness"), "round_trip_us": plant.get("round_trip"),
        **view.timing(plant, ctrl),  # e.g. cia402_sync: the master's SYNC loop
        "controller_compute_us": ctrl.get("compute"),  # wall time of law + encode + send
        "controller_cycle_cpu_us": ctrl.get("cycle_cpu"),  # CPU of receive .. send, per cycle
        "controller_path": ctrl.get("controller_path"),  # "compiled" | "python: <why>"
        "controller_path_cycles": ctrl.get("controller_path_cycles"),  # compiled: kernel/python
        "late_commands": plant.get("late_commands", 0),
        "commands": plant.get("commands"),  # realtime: on_time, late_applied, dropped_stale
        "frames_rejected": rejected,
        "faults": _faults_by_side(plant, ctrl),  # injected by [faults], bridge/can/bus_faults.py
        "clamps": {**plant.get("clamps", {}), **ctrl.get("clamps", {})},
        "plant_safe_reason": plant.get("safe_reason"),
        "controller_stop_reason": ctrl.get("stop_reason"),
        "plant_final_state": plant.get("final_state"),
        "controller_final_state": ctrl.get("final_state"),
        "stopped_by": plant.get("stopped_by") or ctrl.get("stopped_by"),
        "trace": _stats(out / TRACE_STATS_FILE) or None}}


def _faults_by_side(plant: dict, ctrl: dict) -> dict[str, int]:
    """Faults injected on each side's send path, ``side.kind`` -> count (as frames_rejected)."""
    out: dict[str, int] = {}
    for side, stats in (("plant", plant), ("controller", ctrl)):
        injected = (stats.get("faults") or {}).get("injected", {})
        out.update({f"{side}.{kind}": n for kind, n in injected.items()})
    return out


# -- command line ----------------------------------------------------------------------------
EPILOG = """\
configs (--config FILE; bus.protocol picks the plant side, see docs/deploying.md):
{configs}
examples:
  smc-hil hil --out runs/hil                                     # smc-dbc, embedded bus, lockstep
  smc-hil hil --config hil_configs/realtime.toml --out runs/rt   # wall-clock paced, 1 kHz
  smc-hil hil --config hil_configs/cia402-sim.toml --out runs/c  # two simulated CiA 402 drives
  smc-hil hil --config hil_configs/cia402-sim.toml --set cia402.sim.fault_kind=fault --out r
  smc-hil hil --duration 2 --set suboptimal.V_M1=80 --out runs/x # scenario keys pass through
writes DIR/result.csv (row k: y(t_k), the u_k that acted over [t_k, t_k+1), controller signals),
DIR/metrics.json (simulate's keys, timing, protocol report), DIR/figures/, DIR/trace.blf (every
frame), plant.csv, controller.csv, *_stats.json, *.log. Exit 0 ok; 1 a side failed; 2 a user
error; 3 incomplete; 4 went safe (a [safety] limit, a watchdog, a drive fault or quick stop);
5 realtime deadlines missed beyond timing.max_miss_fraction; 6 did not reach the scenario's
[goals]; one line on stderr says why (smc_hil/exit_codes.py, metrics.json "outcome").
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG.format(configs=config_index())
    add_run_arguments(parser, "output folder: result.csv, metrics.json, figures/, trace, logs")
    parser.add_argument("--monitor", action="store_true",
                        help="also start `smc-hil monitor` on the run's bus (prints its URL)")


def run(args: argparse.Namespace) -> int:

    cfg, scenario = load_run(args)
    config = RunConfig.of(cfg)
    refusal = run_view(config).refusal()
    if refusal:
        raise UserError(f"{config.source}: {refusal}")
    check_plant(scenario)
    n_cycles = cycle_count(cfg, scenario)
    metadata = scenario_metadata(scenario)  # contradictory bounds are refused before any output
    _check_bus_opens(config.bus)
    out = prepare_out_dir(args.out)
    run_ = HilRun(config, out, n_cycles, metadata, monitor=args.monitor, scenario=scenario,
                  interface=derive_interface(cfg, scenario))
    status = run_.run()
    report_failures(out)
    print_summary(out)
    outcome = _stats(out / "metrics.json").get("outcome", {})
    if status in exit_codes.OUTCOMES and status != exit_codes.OK:
        why = "; ".join(outcome.get("reasons") or []) or "see the process logs"
        print(f"smc-hil: hil: {exit_codes.NAMES[status]}: {why}", file=sys.stderr)
    return status


def _check_bus_opens(bus: BusConfig) -> None:
    """Open and close a bus that exists without ``hil`` (socketcan, hardware) once before
    anything is written: a missing vcan0 or driver is a user error with nothing on disk (the
    trace file is created before the run opens its own bus). The embedded bus is ``hil``'s own."""
    if bus.transport != "embedded":
        open_transport(bus).close()


def scenario_metadata(scenario) -> dict:
    """The run parameters simulate also reports: controller, conditions on V_M, duration."""
    return {"controller": scenario.run["controller"], "family": scenario.family,
            "scenario_file": scenario.source, "duration_s": scenario.run["duration_s"],
            **conditions_summary(scenario)}


def print_summary(out: Path) -> None:
    """A few lines of metrics.json a person looks at first."""
    path = out / "metrics.json"
    if not path.is_file():
        return
    m = json.loads(path.read_text())
    t = m.get("timing", {})
    keys = ("final_q1", "final_q1_ref", "final_lambda", "final_lambda_ref",
            "max_abs_s1_after_1s", "max_abs_s2_after_1s")
    if m.get("controller") == "suboptimal":  # the V_M conditions are that algorithm's only
        keys += ("vm_conditions_ok",)
    # one count of cycles, named: the control cycles; the protocol names its own (CiA 402: the
    # SYNC total with the state walks' SYNCs) and which lateness and round trip it measures
    walks, (late_name, late), (trip_name, trip) = part(t["protocol"], "run_view").summary(t)
    lines = [f"wrote {out}/: metrics.json, result.csv, figures/, the CAN trace, process logs",
             "  " + ", ".join(f"{k} {_short(m[k])}" for k in keys if k in m),
             f"  {t.get('cycles')} control cycles ({t.get('mode')}, {t.get('transport')}{walks}), "
             f"deadline misses {_by_side(t.get('deadline_misses_by_side'), t.get('cycles_by_side'))}, "
             f"frames rejected "
             f"{sum((t.get('frames_rejected') or {}).values())}, clamps "
             f"{sum((t.get('clamps') or {}).values())}"]
    if t.get("mode") == "realtime":
        lines.append(f"  {late_name} p99 {_us(late)}, {trip_name} p50/p99 "
                     f"{_us(trip, 'p50_us')}/{_us(trip)}")
    o = m.get("outcome", {})
    lines.append(f"  outcome: {o.get('status')}" + (f" ({'; '.join(o['reasons'])})"
                                                     if o.get("reasons") else ""))
    print("\n".join(lines))


def _by_side(misses: dict | None, cycles: dict | None = None) -> str:
    if not misses:
        return "0 (lockstep: no deadlines)"
    return ", ".join(f"{side} {n}" + (f" of {cycles[side]} deadlines" if side in (cycles or {}) else "")
                     for side, n in misses.items())


def _us(p: dict | None, key: str = "p99_us") -> str:
    value = (p or {}).get(key)
    return "-" if value is None else f"{value:.0f} us"


def _short(value) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


#: The roles ``hil`` stopped itself (SIGTERM, then SIGKILL), beside exit_codes.json.
STOPPED_FILE = "stopped_by_hil.json"
#: How report_failures names a process that is not a side of the loop.
PROCESS_NAMES = {SERVER_ROLE: "embedded CAN bus (bridge.can.can_hub)"}


def report_failures(out: Path) -> None:
    """One line per process that failed (a child with an error status, the embedded bus's server
    that exited mid-run), with the signal that killed it or the last line of its log."""
    path, stopped_path = out / "exit_codes.json", out / STOPPED_FILE
    codes = json.loads(path.read_text()) if path.is_file() else {}
    stopped = set(json.loads(stopped_path.read_text())) if stopped_path.is_file() else set()
    for role, code in codes.items():
        if role in stopped:  # hil ended it (after another's failure or a signal): not a cause
            continue
        if role == SERVER_ROLE or code not in (None, *exit_codes.OUTCOMES):  # an outcome gets
            log = out / f"{role}.log"  # its own line (the outcome's reasons)
            lines = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
            why = (f"killed by {signal.Signals(-code).name}" if isinstance(code, int) and code < 0
                   and -code in signal.valid_signals() else lines[-1] if lines else "no output")
            print(f"smc-hil: {PROCESS_NAMES.get(role, role)} exited with status {code}: {why} "
                  f"(see {log})", file=sys.stderr)
