"""The closed loop of ``smc-hil simulate`` in one process (FMU stepped by FMPy, controller in Python).

Sample timing (the schedule of :mod:`bridge.core.cycle`): in cycle k the plant's outputs at t_k
are measured, the controller computes u_k, the plant applies u_k over [t_k, t_{k+1}) (zero-order hold) and
steps. Row k of the result holds t_k, the plant outputs at t_k, u_k and the controller signals
after step k. Optional hooks pass measurements and commands through a quantizer (the CAN
codec's), so that a lockstep HIL run can equal this loop sample by sample.

Coupling (``COUPLINGS``): ``sequential`` is the order above (controller, then plant: a
Gauss-Seidel step). ``parallel`` is the Jacobi step of co-simulation masters (libcosim, FMPy's
SSP simulation and container FMU): plant and controller step at once from the values of the
last exchange, so the plant applies over [t_k, t_k+1) the command u_{k-1} computed from
y(t_k-1) (u_{-1} = the initial command) -- one control period more delay, the timing of a
realtime HIL run without jitter. Row k then holds the command that acted over [t_k, t_k+1)
(u_{k-1}) and the controller signals computed from y(t_k). A measured command (the adaptive
law's u2) is in sequential the one that acted over [t_k-1, t_k); in parallel it is the
controller's previous command u_{k-1}, as a master carries it (the SSP wires the controller
FMU's u2 output back to its u2_applied input: the plant FMU has no output of its applied u2),
one period newer than the u2 that acted. ``first_exchange = "zero"`` (parallel only) starts
the loop as FMPy's ``simulate_ssp`` does, which sets every connected input to 0.0 before the
first step: the plant applies 0 over [t_0, t_1) and the controller's first measurement is all
zeros (default ``"outputs"``: u(0) and y(t_0), as libcosim and the container FMU pass them).

Actuation phase (``actuation_phase``, ``--actuation-phase``; sequential only): u_k acts from
a_k = t_k + phase * period on (:func:`bridge.core.cycle.sub_steps`): the plant steps [t_k, a_k)
with u_k-1 and [a_k, t_k+1) with u_k -- the timing of a realtime HIL run at that phase without
jitter, and what a lockstep run at that phase equals bit for bit. Row k then holds u_k (acting
from a_k); the measured command is the one in force at t_k, u_k-1. Phase 0 (the default) is the
sequential loop unchanged; a whole period (phase 1) is ``--coupling parallel``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping

import numpy as np
from tqdm import tqdm

from bridge.config.scenario import conditions_summary, linear_summary, make_controller
from bridge.core.cycle import PHASE_AT_SAMPLE, PHASE_NEXT_BOUNDARY, cycle_count, cycle_time_s, period_s, sub_steps
from bridge.core.outcome import judge
from bridge.core.safety import SafetyMonitor
from bridge.plant.plant_map import open_plant
from smc_hil.errors import UserError

Hook = Callable[[Mapping[str, float]], Mapping[str, float]]

#: Columns per scenario family, in CSV order: (plant outputs, commands, controller signals).
COLUMNS = {
    "robot": (("q1", "q1_dot", "lambda", "friction", "stuck"), ("u1", "u2"),
              ("q1_ref", "lambda_ref", "s1", "s2")),
    "drive": (("x1", "x2", "friction", "stuck"), ("u",), ("x1_ref", "s")),
}
#: How plant and controller are stepped (module text): controller-then-plant, or Jacobi.
COUPLINGS = ("sequential", "parallel")
#: What the first exchange of a parallel loop carries (module text).
FIRST_EXCHANGES = ("outputs", "zero")
#: Progress-bar refresh interval [steps]: updating every step would cost more than the loop.
_PROGRESS_EVERY = 2000


class ClosedLoop:
    """One closed-loop run; ``run()`` fills ``series`` row by row, ``n`` rows are complete.

    Parameters
    ----------
    scenario : bridge.config.scenario.Scenario (rate, duration and FMI version are read from it).
    kind : controller kind (``None``: the scenario's default).
    quantize_meas, quantize_cmd : optional hooks applied to the measurement dict handed to the
        controller and to the command dict before it reaches the plant.
    channel : optional bus between plant and controller (e.g. ``bridge.can.fault_channel``), which
        carries y(t_k) to the controller and its command back and returns the command the plant
        applies over [t_k, t_k+1): ``exchange(k, meas, control) -> cmd`` (``control(meas)``
        steps the controller) and ``stats() -> dict`` (metadata ``channel``). None: direct.
    fmu_path : the plant ``.fmu`` to load (default: the cached build of ``fmu_src.build``).
    coupling : ``"sequential"`` (default) or ``"parallel"`` (``COUPLINGS``, module text).
    first_exchange : ``"outputs"`` (default) or ``"zero"`` (parallel only; module text).
    actuation_phase : 0 <= phase < 1, u_k acts from t_k + phase * period (sequential only;
        module text; default 0).
    """

    #: Which loop steps the run (bridge/sim/compiled_loop.py: "compiled"); ``engine_fallback``
    #: says why a run asked to be compiled runs here.
    engine = "python"
    engine_fallback: str | None = None

    def __init__(self, scenario, kind: str | None = None, quantize_meas: Hook | None = None,
                 quantize_cmd: Hook | None = None, channel=None, fmu_path=None,
                 coupling: str = "sequential", first_exchange: str = "outputs",
                 actuation_phase: float = PHASE_AT_SAMPLE) -> None:
        self.actuation_phase = check_simulate_phase(actuation_phase, coupling)
        if coupling not in COUPLINGS:
            raise UserError(f"coupling: {coupling!r} is not allowed (allowed: {', '.join(COUPLINGS)})")
        if first_exchange not in FIRST_EXCHANGES or (first_exchange == "zero" and coupling != "parallel"):
            raise UserError(f"first exchange: {first_exchange!r} is not allowed with coupling "
                            f"{coupling!r} (allowed: zero with parallel only, or outputs)")
        self.first_exchange = first_exchange
        if coupling == "parallel" and channel is not None:
            # a channel decides itself which command acts when: the two would stack delays
            raise UserError("coupling 'parallel' cannot be combined with a bus channel ([faults])")
        self.coupling = coupling
        self.scenario = scenario
        self.kind = kind or scenario.run["controller"]
        self.controller = make_controller(scenario, self.kind)
        self.quantize_meas, self.quantize_cmd = quantize_meas, quantize_cmd
        self.channel, self.fmu_path = channel, fmu_path
        self.dt = period_s(scenario.run["rate_hz"])
        self.steps = cycle_count(scenario.run["duration_s"], scenario.run["rate_hz"])
        self.outputs, self.commands, self.signals = COLUMNS[scenario.family]
        extra = tuple(k for k in self.controller.signals() if k not in self.signals)
        self.signals = self.signals + extra
        rows = self.steps + 1
        self.series = {name: np.full(rows, np.nan)
                       for name in ("time",) + self.outputs + self.commands + self.signals}
        self.n = 0
        self.wall_time_s = 0.0
        self.safety = SafetyMonitor(scenario.data.get("safety"), self.dt)
        self.safety_stop: dict | None = None  # {"k", "t_s", "reason"} where [safety] ended the run

    def run(self, progress: bool = False) -> dict[str, np.ndarray]:
        """Run the loop; return the series (also on ``self.series``; ``self.n`` rows valid)."""
        start = time.perf_counter()
        with open_plant(self.scenario, self.fmu_path) as plant, \
                progress_bar(self.steps, progress) as bar:
            plant.initialize(0.0)
            self._loop(plant, bar)
        self.wall_time_s = time.perf_counter() - start
        return self.series

    def _loop(self, plant, bar) -> None:
        ctl, dt, n_steps = self.controller, self.dt, self.steps
        qm, qc, ch = self.quantize_meas, self.quantize_cmd, self.channel
        meas_names = ctl.measurement_names
        cols_out = [(self.series[c], c) for c in self.outputs]
        cols_cmd = [(self.series[c], c) for c in self.commands]
        cols_sig = [(self.series[c], c) for c in self.signals]
        col_t = self.series["time"]
        applied = dict(ctl.initial_command())
        zero = self.first_exchange == "zero"
        if zero:                             # FMPy's simulate_ssp: connected inputs start at 0.0
            applied = dict.fromkeys(applied, 0.0)
        plant.set_inputs(applied)            # u(0-) acts at t0: y(t0) reflects it (feedthrough)
        y = plant.outputs()
        parallel = self.coupling == "parallel"
        split = self.actuation_phase > PHASE_AT_SAMPLE   # two plant steps per cycle
        pending = dict(applied)              # parallel: the command of the last exchange
        echo = pending if parallel else applied   # the measured command (module text)
        for k in range(n_steps + 1):
            t = cycle_time_s(k, dt)
            seen = dict.fromkeys(y, 0.0) if zero and k == 0 else y
            meas = {n: (seen[n] if n in seen else echo[n]) for n in meas_names}
            if qm is not None:
                meas = qm(meas)
            if ch is not None:
                cmd = ch.exchange(k, meas, lambda m: ctl.step(t, m, dt))  # noqa: B023 (called now)
            else:
                cmd = ctl.step(t, meas, dt)
            if qc is not None:
                cmd = qc(cmd)
            if self.safety and self._unsafe(k, t, y, cmd):
                break
            if parallel:                         # u_k acts one period later (Jacobi step)
                acting = dict(pending)
                pending.update(cmd)              # the echo of the next cycle (module text)
                cmd = acting
            held = dict(applied) if split else applied   # in force over [t_k, a_k)
            applied.update(cmd)
            sig = ctl.signals()
            col_t[k] = t
            for arr, c in cols_out:
                arr[k] = y[c]
            for arr, c in cols_cmd:
                arr[k] = cmd[c]
            for arr, c in cols_sig:
                arr[k] = sig[c]
            self.n = k + 1
            if k < n_steps and split:
                for st in sub_steps(k, dt, self.actuation_phase):
                    y = plant.step(st.t_s, st.h_s, cmd if st.new else held)
            elif k < n_steps:
                y = plant.step(t, dt, cmd)
            if bar is not None and k % _PROGRESS_EVERY == 0:
                bar.update(min(_PROGRESS_EVERY, n_steps - bar.n))

    def _unsafe(self, k: int, t: float, y, cmd) -> bool:
        """[safety]: True (and ``safety_stop`` set) if y(t_k) or u_k violates a limit; the
        loop then ends before u_k acts, as the bus's monitor stops it before it is sent."""
        reason = self.safety.check_measurement(y) or self.safety.check_command(cmd)
        if reason is not None:
            self.safety_stop = {"k": k, "t_s": t, "reason": reason}
        return reason is not None

    def outcome(self):
        """The run's :class:`bridge.core.outcome.RunOutcome` (went safe, incomplete, converged)."""
        stop = self.safety_stop
        safe = [f"at t = {stop['t_s']:.6g} s (cycle {stop['k']}): {stop['reason']}"] if stop else []
        short = [f"{self.n} of {self.steps + 1} samples"] if self.n < self.steps + 1 else []
        return judge(self.valid_series(), self.scenario, went_safe=safe, incomplete=short)

    def valid_series(self) -> dict[str, np.ndarray]:
        """The completed rows only (all of them after a full run)."""
        return {k: v[: self.n] for k, v in self.series.items()}

    def metadata(self) -> dict:
        """Run parameters for metrics.json."""
        sc = self.scenario
        meta = {"scenario": sc.name, "scenario_file": sc.source, "family": sc.family,
                "description": sc.run["description"], "controller": self.kind,
                "rate_hz": sc.run["rate_hz"], "dt_s": self.dt, "duration_s": sc.run["duration_s"],
                "fmi_version": sc.run["fmi_version"], "plant_model": sc.model,
                "plant_fmu": sc.plant_fmu["path"] if sc.plant_fmu else None, "steps": self.steps,
                "completed_rows": self.n, "wall_time_s": round(self.wall_time_s, 3),
                "safety_stop": self.safety_stop, "coupling": self.coupling,
                "first_exchange": self.first_exchange, "engine": self.engine,
                "actuation_phase": (PHASE_NEXT_BOUNDARY if self.coupling == "parallel"
                                    else self.actuation_phase),
                "V_M_per_step_bound": _vm_per_step(sc, self.kind, self.dt)}
        meta.update(conditions_summary(sc))
        meta.update(linear_summary(sc, self.kind))
        if self.engine_fallback is not None:
            meta["engine_fallback"] = self.engine_fallback
        if self.channel is not None:
            meta["channel"] = self.channel.stats()
        return meta


def check_simulate_phase(phase: float, coupling: str, flag: str = "--actuation-phase") -> float:
    """The actuation phase of a ``simulate`` loop: 0 <= phase < 1, above 0 with sequential
    coupling only (parallel is a whole period already); else a UserError naming ``flag``."""
    try:
        phase = float(phase)
    except (TypeError, ValueError):
        phase = float("nan")
    if not PHASE_AT_SAMPLE <= phase < PHASE_NEXT_BOUNDARY:
        raise UserError(f"{flag}: value {phase!r} is not allowed (allowed: 0 <= phase < 1, a "
                        "fraction of the period; a whole period: --coupling parallel)")
    if phase > PHASE_AT_SAMPLE and coupling != "sequential":
        raise UserError(f"{flag}: value {phase!r} is not allowed with coupling {coupling!r} "
                        "(allowed: 0 with parallel, which acts a whole period later)")
    return phase


class _NoBar:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def progress_bar(total: int, enabled: bool):
    """The bar of a run on stderr, ``total`` steps (a disabled one is None)."""
    if not enabled:
        return _NoBar()
    # delay: the bar appears only for runs longer than a second
    return tqdm(total=total, file=sys.stderr, delay=1.0, unit="step", unit_scale=True,
                leave=False)


def _vm_per_step(scenario, kind: str, dt: float) -> dict | None:
    """V_M dt per channel: the largest |du| per step the sub-optimal law can make."""
    if kind != "suboptimal":
        return None
    sub = scenario.data["suboptimal"]
    names = ("1", "2") if scenario.family == "robot" else ("",)
    return {f"u{n}": sub[f"V_M{n}"] * dt for n in names}
