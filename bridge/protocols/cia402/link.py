"""The ``cia402`` plant-link backend: the controller process facing CiA 402 drives.

Registered in :data:`bridge.config.hil_config.PROTOCOLS`; implements :class:`bridge.protocols.smc_dbc.link.PlantLink`.
The master is the SYNC producer: ``wait_cycle`` sends the SYNC of cycle k and returns the TPDO
measurement. ``lockstep``: every SYNC goes out at once (paced by the TPDO answers). ``realtime``:
every SYNC -- bring-up, cycles, quick-stop ramp, shutdown -- goes out at the next absolute
deadline start + d / rate (:class:`bridge.core.cycle_engine.CycleEngine`: sleep, then spin
``timing.spin_s``; with ``cia402.sync_producer = "bcm"`` the kernel sends them instead);
a SYNC late by whole periods skips those deadlines (counted in ``deadline_misses``, never a
burst of SYNCs), and the cycle index k counts SYNCs, not deadlines: the simulated plant steps one
period per SYNC, so t_k = k / rate stays its time (on real drives a skipped deadline stretches
one period, the drive holding its torque);
``send_command(k, u_k)`` writes the RPDOs that the drives latch at SYNC k+1 and apply over
[t_k+1, t_k+2), as cyclic-synchronous drives do (one period of transport delay, as a realtime
smc-dbc run; docs/protocol-cia402.md). Faults, lost heartbeats, EMCY and safety violations quick-stop
the drives and end the run with :class:`~bridge.protocols.smc_dbc.link.PlantFinished`; the reason is in
``stats()["cia402"]["stop_reason"]``.

When the TPDOs are read (``cia402.tpdo_read``). ``"on_arrival"`` (absent): ``wait_cycle`` paces,
sends SYNC k (the RPDOs of u_k-1 with it on the unix bus) and waits in the socket for its
TPDOs: the master wakes twice a cycle, at the deadline and at the answer. ``"before_sync"``
(realtime, loop SYNCs): ``send_command(k, u_k)`` paces and sends SYNC k+1 with u_k's RPDOs;
``wait_cycle`` sleeps until ``timing.spin_s`` before the deadline after it -- where the engine
would begin to spin -- and reads the TPDOs of SYNC k+1, waiting in the socket by then: one
wake-up a cycle, then receive, compute, send (the order of ros2_control and SOEM), the law's
time taken from the spin. The same SYNCs, the same RPDO latched at the same SYNC, the same
measurements (the drives latch at SYNC); the TPDOs must be in by the read point (else it waits
for them as ever) and the law must finish within the spin (else that SYNC is late: its
lateness). The round trip is then the last TPDO's bus stamp minus the SYNC's. A cycle without
a command (lost TPDOs) falls back to one ``on_arrival`` cycle.

Master cycle CPU (``stats()["cia402"]["master_cycle_cpu_us"]``): the thread's CPU time of one
control cycle, from ``wait_cycle`` (SYNC, TPDOs, supervision, measurement) through the law to
``send_command`` (allocation, RPDOs), without the pacing wait before the SYNC deadline (the
cycle engine's sleep and spin, ``sync_pacing_cpu_us``: the floor's own cost, not the cycle's;
before_sync: from the read point through the SYNC sent, the spin before it excluded, the
sleep to the read point booked with the pacing).
The controller's ``cycle_cpu`` counts the spin as well.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Mapping, Sequence

from bridge.can.transport import BUS_LOST_ERRORS, open_transport
from bridge.config.hil_config import run_cycle_count
from bridge.config.run_config import RunConfig
from bridge.core.cycle import Watchdog, cycle_time_s
from bridge.core.cycle_engine import CycleEngine
from bridge.core.lifecycle import DurationLog, percentiles_us
from bridge.core.link import Cycle, PlantFinished
from bridge.core.outcome import Deadlines
from bridge.core.safety import SafetyMonitor
from bridge.protocols.cia402.cyclic import CyclicError
from bridge.protocols.cia402.master import FAULT_STATES, Cia402Link, DriveError
from bridge.protocols.cia402.network import close_network, open_network
from bridge.protocols.cia402.schema import Cia402Settings
from smc_hil.errors import ConfigError, UserError

log = logging.getLogger(__name__)

#: SYNCs beyond the run's cycles whose lateness is kept: bring-up, quick-stop ramp, shutdown.
SYNC_MARGIN = 2000
#: Why a SYNC missed its deadline (:func:`miss_cause`), as controller_stats.json counts them.
MISS_CAUSES = ("tpdos", "cycle", "wake-up")


def miss_cause(now_ns: int, deadline_ns: int, late_after_ns: int, tpdos_done_ns: int) -> str:
    """Why the SYNC of ``deadline_ns`` would miss it, as seen when its pacing begins at
    ``now_ns`` (perf_counter [ns]; a miss is a wake-up more than ``late_after_ns`` late):
    ``"tpdos"`` -- the last cycle was still waiting for its TPDOs past that point (the drives
    answered late or not at all and the window ran on, ``tpdos_done_ns``); ``"cycle"`` -- the
    TPDOs were in, the master's own work (supervision, law, RPDOs, rows, or the master
    preempted in it) ran past it; ``"wake-up"`` -- the master was waiting in time and woke
    late (the scheduler)."""
    limit = deadline_ns + late_after_ns
    if now_ns <= limit:
        return "wake-up"
    return "tpdos" if tpdos_done_ns > limit else "cycle"


#: Control-cycle misses described one by one in controller_stats.json ``miss_log`` (the first).
MISS_LOG_MAX = 200


def miss_record(k: int, cause: str, sync_sent_ns: int, tpdos_done_ns: int, paced_ns: int,
                late_ns: int) -> dict:
    """One miss as ``miss_log`` keeps it: cycle ``k`` (the last measured), its :func:`miss_cause`,
    and where the time went [us] -- ``answer_us`` the last SYNC sent to the end of its TPDO wait
    (the drives' answer), ``work_us`` from there to the pacing of the missed SYNC (the master's
    own work, or the master preempted in it), ``late_us`` how late that SYNC went out (all on
    perf_counter [ns]). A stall of the drives shows in answer_us, one of the master in work_us,
    the scheduler's in late_us alone."""
    return {"k": k, "cause": cause, "answer_us": round((tpdos_done_ns - sync_sent_ns) / 1e3, 1),
            "work_us": round((paced_ns - tpdos_done_ns) / 1e3, 1), "late_us": round(late_ns / 1e3, 1)}


def n_cycles(run: RunConfig) -> int:
    """Cycles of the run (:func:`bridge.config.hil_config.cycle_count`): the link is built from
    the config alone (``make_plant_link``); a run.toml fixes run.duration_s, a user's config
    may leave it to the scenario, which is then loaded."""

    return run_cycle_count(run)


class Cia402PlantLink:
    """Two CiA 402 drives and a force sensor as the controller's plant (see module doc)."""

    def __init__(self, cfg: dict, measurement_names: Sequence[str],
                 command_names: Sequence[str]) -> None:
        # built from the checked dict as every link is (make_plant_link); typed from here on
        self.config = RunConfig.of(cfg)
        self.c: Cia402Settings = self.config.protocol_settings
        source = self.config.source
        for name in measurement_names:
            if name not in self.c.measurements:
                raise ConfigError(source, f"cia402.measurements.{name}", "missing key: the "
                                  "controller measures it", "a source such as x.position")
        if tuple(command_names) != ("u1", "u2"):
            raise UserError(f"{source}: bus.protocol cia402 drives u1, u2; this controller "
                            f"commands {', '.join(command_names)}")
        self.period_s = self.config.timing.period_s
        self.realtime = self.config.timing.realtime
        self.bcm = self.c.sync_producer == "bcm"  # the kernel paces the SYNCs
        self.safety = SafetyMonitor(self.config.safety and self.config.safety.limits(), self.period_s)
        self.transport = self.network = self.link = None
        self.k = 0
        self._pending: Cycle | None = None
        self.tpdo_watchdog = Watchdog(self.c.max_missed_cycles)  # the master's measurements
        self.stop_reason: str | None = None
        self.recoveries: list[str] = []
        self.enabled = self._started = False
        self.n_cycles = n_cycles(self.config)
        self.engine: CycleEngine | None = None  # realtime, loop producer: the SYNC deadlines
        self._cycles_from: tuple[int, ...] | None = None
        self._cycles_to: tuple[int, ...] | None = None
        self._deadline = 0
        self.master_cpu_ns = DurationLog()  # per control cycle, pacing excluded (module doc)
        self.pacing_cpu_ns = DurationLog()  # the pacing wait's CPU per SYNC (the spin)
        self._cycle_cpu0: int | None = None  # thread CPU at the start of the open cycle [ns]
        self._paced_ns = 0  # pacing CPU inside the open cycle [ns]
        self._tpdos_done_ns = 0  # perf_counter when the last cycle's TPDO wait ended [ns]
        #: cia402.tpdo_read = "before_sync" (realtime, loop SYNCs): send_command sends the next
        #: SYNC, wait_cycle reads its TPDOs spin_s before the deadline after (module doc)
        self.read_before_sync = (self.realtime and not self.bcm
                                 and self.c.tpdo_read == "before_sync")
        self._sync_out: int | None = None  # SYNCs before the one send_command sent, if it did
        self._read_wait_ns = 0  # CPU of the wait for the read point, booked with the pacing [ns]
        #: the control cycles' deadline misses by cause (:func:`miss_cause`)
        self.miss_causes: Counter[str] = Counter()
        self.miss_log: list[dict] = []  # the first MISS_LOG_MAX of them, one by one (miss_record)

    # -- PlantLink ---------------------------------------------------------------------------
    def open(self) -> None:
        self.transport = open_transport(self.config.bus)
        self.network = open_network(self.transport.bus)
        self.link = Cia402Link(self.network, self.c, self.period_s,
                               self._pace if self.realtime and not self.bcm else None)
        self.link.cyclic.read_before_sync = self.read_before_sync

    def _pace(self) -> None:
        """Realtime: wait for the next SYNC deadline; skip those already missed (module doc)."""
        if self.engine is None:  # the first SYNC (after the SDO configuration) is deadline 0
            self.engine = self.config.timing.cycle_engine(self.n_cycles + SYNC_MARGIN)
            self.engine.start()
        cpu0, now_ns = time.thread_time_ns(), time.perf_counter_ns()
        engine, missed = self.engine, self.engine.missed
        cause = miss_cause(now_ns, engine.deadline_ns(self._deadline), engine.late_after_ns,
                           self._tpdos_done_ns)
        deadline_ns = engine.deadline_ns(self._deadline)
        self._deadline += 1 + engine.wait(self._deadline)
        if engine.missed > missed and self._cycles_from is not None and self._cycles_to is None:
            self.miss_causes[cause] += engine.missed - missed  # a control cycle's miss: why
            if len(self.miss_log) < MISS_LOG_MAX:
                late_ns = time.perf_counter_ns() - deadline_ns
                self.miss_log.append(miss_record(self.k, cause, self.link.cyclic.sent_ns,
                                                 self._tpdos_done_ns, now_ns, late_ns))
        paced = time.thread_time_ns() - cpu0
        self._paced_ns += paced
        self.pacing_cpu_ns.append(paced + self._read_wait_ns)
        self._read_wait_ns = 0

    def _wait_read_point(self) -> int:
        """before_sync: sleep until ``timing.spin_s`` before the next SYNC deadline (where the
        engine would start to spin), the last SYNC's TPDOs waiting in the socket by then; its
        CPU is the pacing's. Returns the thread CPU after it [ns]: the cycle's start."""
        cpu0 = time.thread_time_ns()
        engine = self.engine
        wait_ns = engine.deadline_ns(self._deadline) - engine.spin_ns - time.perf_counter_ns()
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        cpu1 = time.thread_time_ns()
        self._read_wait_ns = cpu1 - cpu0
        return cpu1

    def _bring_up(self, timeout_s: float) -> None:
        """First cycle: wait for the nodes, configure them, enable (or, dry run, only read)."""
        self._started = True
        try:
            self.link.wait_for_nodes(timeout_s)
            if self.c.dry_run:
                self.link.configure()
                self.n_cycles = min(self.n_cycles, self.c.dry_run_cycles)
                meas = self.link.read_only()
            else:
                meas = self.link.start()
                self.enabled = True
        except UserError as exc:  # a node refused the configuration (SdoRefused) or 0x6076
            self.stop_reason = f"set-up refused: {exc}"
            raise UserError(f"{self.config.source}: {exc}") from None
        except (DriveError, CyclicError) as exc:
            self.stop_reason = f"bring-up failed: {exc}"
            raise UserError(f"CiA 402 bring-up failed: {exc}") from None
        self._pending = Cycle(0, 0.0, meas, time.perf_counter_ns())
        self._tpdos_done_ns = self._pending.received_ns
        self._cycles_from = self._counts()  # the timing report covers the control cycles only

    def wait_cycle(self, timeout_s: float) -> Cycle | None:
        if self.stop_reason is not None:
            raise PlantFinished(self.k)
        if not self._started:
            self._bring_up(timeout_s)
        if self._pending is not None:
            cycle, self._pending = self._pending, None
            return self._checked(cycle)
        if self.k >= self.n_cycles:
            raise PlantFinished(self.k)
        if self.c.dry_run:
            return self._dry_cycle()
        if self._sync_out is not None:  # before_sync: this cycle's SYNC went out with u_k-1
            syncs_before, self._sync_out = self._sync_out, None
            self._cycle_cpu0, self._paced_ns = self._wait_read_point(), 0
            complete = self.link.collect()
        else:
            self._cycle_cpu0, self._paced_ns = time.thread_time_ns(), 0
            syncs_before = self.link.cyclic.stats.syncs
            try:
                complete = self.link.sync_wait()
            except CyclicError as exc:
                self._halt(str(exc))
                raise PlantFinished(self.k) from None
        self._tpdos_done_ns = time.perf_counter_ns()  # the TPDO wait is over (miss_cause)
        # Every SYNC is a plant period, answered or not (bcm: also those the loop passed over):
        # t_k stays the plant's time.
        self.k += self.link.cyclic.stats.syncs - syncs_before
        if self.k >= self.n_cycles:  # u_{n-1} applied, the plant is at t_n: the run is done
            self._end_cycles()
            raise PlantFinished(self.k)
        if not complete:
            return self._lost()
        self.tpdo_watchdog.valid()
        problem = self.link.problem()
        if problem is not None and not self._recovered(problem):
            self._halt(problem)
            raise PlantFinished(self.k)
        return self._checked(Cycle(self.k, cycle_time_s(self.k, self.period_s),
                                   self.link.measurement(), time.perf_counter_ns()))

    def send_command(self, k: int, cmd: Mapping[str, float]) -> None:
        if self.stop_reason is not None:
            return
        reason = self.safety.check_command(cmd)
        if self.c.dry_run:
            self._print_dry(k, cmd, reason)
            return
        if reason is not None:
            self._halt(reason)
            return
        self.link.command(cmd)
        if self.read_before_sync and self._cycle_cpu0 is not None:
            self._sync_out = self.link.cyclic.stats.syncs
            self.link.send_sync()  # at its deadline, the RPDOs with it; TPDOs read next cycle
        if self._cycle_cpu0 is not None:  # a control cycle ends with its RPDOs sent
            self.master_cpu_ns.append(time.thread_time_ns() - self._cycle_cpu0 - self._paced_ns)
            self._cycle_cpu0 = None

    def _dry_cycle(self) -> Cycle:
        self.k += 1
        if self.k >= self.n_cycles:
            raise PlantFinished(self.k)
        return Cycle(self.k, cycle_time_s(self.k, self.period_s), self.link.read_only(),
                     time.perf_counter_ns())

    def _print_dry(self, k: int, cmd: Mapping[str, float], reason: str | None) -> None:
        """Dry run: what would be commanded (the drives stay disabled)."""
        tau = self.link.allocation.forces(cmd["u1"], cmd["u2"])
        permille = self.link.axis_commands(cmd)
        meas = self.link.measurement()
        print(f"dry-run k={k} meas " + " ".join(f"{n}={v:.6g}" for n, v in meas.items())
              + f" -> u1={cmd['u1']:.4g} N u2={cmd['u2']:.4g} N"
              + "".join(f" {n}: {tau[n]:.4g} N = 0x6071 {permille[n]}" for n in tau)
              + (f" [would stop: {reason}]" if reason else ""), flush=True)

    def report(self, state: str, k: int) -> None:
        log.info("controller state %s at cycle %d", state, k)

    def safe_stop(self, reason: str) -> None:
        if self.stop_reason is None and self.link is not None:
            self._halt(reason)

    def stats(self) -> dict:
        ev = self.link.events if self.link else None
        return {"cia402": {
            "stop_reason": self.stop_reason,
            "cycles": self.k,
            # as the statuswords reported them (None: no TPDO came, nothing to report)
            "drive_states": {n: d.reported_state for n, d in self.link.drives.items()}
            if self.link else {},
            "emcy": list(ev.emcy) if ev else [],
            "heartbeat_lost": list(ev.heartbeat_lost) if ev else [],
            "missed_cycles": ev.missed_cycles if ev else 0,
            "fault_resets": ev.fault_resets if ev else 0,
            "recoveries": list(self.recoveries),
            "clamps": self.link.clamps if self.link else 0,
            **self._sync_timing(),
            "syncs": self.link.cyclic.stats.syncs if self.link else 0,
            "late_tpdos": self.link.cyclic.stats.late_tpdos if self.link else 0,
            "missing_tpdos": self.link.cyclic.stats.missing_tpdos if self.link else 0,
            "round_trip_us": percentiles_us(self.link.cyclic.stats.round_trip_ns) if self.link else None,
            "master_cycle_cpu_us": percentiles_us(self.master_cpu_ns),
            "sync_pacing_cpu_us": percentiles_us(self.pacing_cpu_ns),
            "miss_causes": {cause: self.miss_causes[cause] for cause in MISS_CAUSES},
            "miss_log": list(self.miss_log),
        }}

    def deadlines(self) -> list:
        """Realtime: the master's SYNC deadlines over the control cycles, for the run's exit
        status (:func:`bridge.core.outcome.judge`); lockstep has none."""
        if not self.realtime or self._cycles_from is None:
            return []
        timing = self._sync_timing()
        return [Deadlines("controller (SYNC)", timing["deadline_misses"], timing["deadlines"])]

    def _counts(self) -> tuple[int, ...]:
        """SYNC accounting so far: the engine's on_time, late, skipped, lateness samples; the
        bcm SYNCs passed over and phase samples."""
        e, st = self.engine, self.link.cyclic.stats
        return ((e.on_time, e.late, e.skipped, e.n_woken) if e else (0, 0, 0, 0)) + \
            (st.passed_over, len(st.sync_phase_ns))

    def _end_cycles(self) -> None:
        """The control cycles are over (done, halted, closing): freeze their SYNC accounting
        (quick-stop ramp and shutdown SYNCs are not control deadlines)."""
        if self._cycles_from is not None and self._cycles_to is None:
            self._cycles_to = self._counts()

    def _sync_timing(self) -> dict:
        """Over the control cycles (bring-up and shutdown excluded). loop: the SYNCs' lateness
        against their deadlines and the deadline misses of the cycle engine (late SYNCs plus
        skipped deadlines) of ``deadlines`` in all; bcm: the kernel SYNC's phase against the
        ideal grid, the SYNCs this loop passed over."""
        if self._cycles_from is None:
            return {"sync_producer": "bcm" if self.bcm else "loop", "deadline_misses": 0,
                    "skipped_cycles": 0, "deadlines": 0, "sync_lateness_us": percentiles_us([])}
        a, b = self._cycles_from, self._cycles_to or self._counts()
        on_time, late, skipped = (b[i] - a[i] for i in range(3))
        if self.bcm:
            phase = self.link.cyclic.stats.sync_phase_ns[a[5]:b[5]]
            return {"sync_producer": "bcm", "deadline_misses": b[4] - a[4],
                    "skipped_cycles": b[4] - a[4], "deadlines": b[5] - a[5],
                    "sync_lateness_us": percentiles_us(phase)}
        lateness = self.engine.lateness_ns()[a[3]:b[3]] if self.engine else []
        return {"sync_producer": "loop", "deadline_misses": late + skipped, "sync_late": late,
                "skipped_cycles": skipped, "deadlines": on_time + late + skipped,
                "sync_lateness_us": percentiles_us(lateness)}

    def close(self) -> None:
        self._end_cycles()
        try:
            if self.link is not None and self.enabled:
                self.enabled = False
                self.link.stop()
        except (DriveError, *BUS_LOST_ERRORS) as exc:  # a lost bus: no walk down is possible
            log.warning("shutdown: %s", exc)
        finally:
            if self.engine is not None:
                self.engine.stop()  # the collector as it was before the first SYNC
            if self.link is not None:
                self.link.cyclic.stop_producer()
                self.link.stop_heartbeat()
            if self.network is not None:
                close_network(self.network)
                self.network = None
            if self.transport is not None:
                self.transport.closed = True  # the bus was shut down with the network
                self.transport = None

    # -- reactions ---------------------------------------------------------------------------
    def _checked(self, cycle: Cycle) -> Cycle:
        reason = self.safety.check_measurement(cycle.meas)
        if reason is not None:
            self._halt(reason)
            raise PlantFinished(cycle.k)
        return cycle

    def _lost(self) -> None:
        if self.tpdo_watchdog.miss():
            window_ms, missed = self.link.cyclic.window_s * 1e3, self.tpdo_watchdog.missed
            self._halt(f"no complete TPDOs for {missed} SYNCs in a row (each within "
                       f"{window_ms:.4g} ms of its SYNC)")
            raise PlantFinished(self.k)
        return None

    def _recovered(self, problem: str) -> bool:
        """on_fault = "reset": fault reset and re-enable, as often as fault_reset_attempts allows."""
        faulted = any(d.state in FAULT_STATES for d in self.link.drives.values())
        if not faulted or self.c.on_fault != "reset":
            return False
        if self.link.events.fault_resets >= self.c.fault_reset_attempts:
            return False
        log.warning("%s: fault reset", problem)
        syncs_before = self.link.cyclic.stats.syncs
        n_syncs = self.link.fault_reset()
        if n_syncs is None:
            return False
        # every SYNC of the reset was a plant period (with zero torque)
        self.k += self.link.cyclic.stats.syncs - syncs_before
        self.recoveries.append(f"{problem}: fault reset, enabled again at cycle {self.k}")
        return True

    def _halt(self, reason: str) -> None:
        """Quick stop every drive and remember why (the run then ends)."""
        self.stop_reason = reason
        self._end_cycles()
        log.error("CiA 402: quick stop: %s", reason)
        try:
            self.link.quick_stop()
        except Exception as exc:  # the bus may be the problem; the report must still be written
            log.error("quick stop could not be sent: %s", exc)
            self.stop_reason = f"{reason}; the quick stop could not be sent: {exc!r}"
