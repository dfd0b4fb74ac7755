"""HIL acceptance tests without pytest: run a job, read its folder, judge it by the paper's criteria.

A :class:`Run` is one finished ``smc-hil hil`` or ``smc-hil simulate`` job, read back from its run
folder (metrics.json, result.csv, run.toml, scenario.toml, trace.blf); a :class:`Runner` starts
such jobs in subprocesses (``python -m smc_hil.cli ...``, exactly what a user types) and caches
them by their arguments. The ``assert_*`` functions are the acceptance criteria; each failure
message names the figure, its limit and the window it was taken over. The pytest plugin
(``smc_hil.pytest_plugin``) wraps these in the fixtures ``hil`` and ``sim``.

>>> from smc_hil.acceptance import chattering_bound
>>> round(chattering_bound(F=1.32, G2=1.0, V_M=15.0, tau_s=1e-3), 9)   # 4 (F + G2 V_M) tau^2
6.528e-05
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import socket
import subprocess
import sys
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

from bridge.config.scenario import load_scenario
from smc_hil import exit_codes
from smc_hil.errors import UserError
from smc_hil.paths import config_dir

#: Transports that need no hardware: the jobs bring their own bus (hil makes the embedded one).
OWN_BUS = ("embedded", "virtual")
#: Wall time one job may take before the runner gives up on it [s] (the CI VM is slow).
DEFAULT_TIMEOUT_S = 900.0
#: Chattering bound |s_i| <= CHATTER_FACTOR (F_i + G2_i V_Mi) tau^2 (see chattering_bound).
CHATTER_FACTOR = 4.0
#: Transient excluded from the chattering figure when the caller names none [s].
DEFAULT_AFTER_S = 1.0
#: Per family: (sliding output column, V_M key in [suboptimal], metrics key prefix of F, G2).
SLIDING = {"robot": (("s1", "V_M1", "ch1"), ("s2", "V_M2", "ch2")),
           "drive": (("s", "V_M", "ch"),)}
#: Per family: the tracked quantities (column, reference column or None for |column|, unit).
TRACKED = {"robot": (("q1", "q1_ref", "m"), ("lambda", "lambda_ref", "N")),
           "drive": (("x1", "x1_ref", "m"), ("x2", None, "m/s"))}


class RunError(UserError):
    """A job that could not be judged: a user error (exit 2) or a folder without results."""


# -- one finished run ------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    """One finished job and everything it wrote.

    ``kind`` is ``"hil"`` or ``"simulate"``, ``dir`` the run folder, ``command`` the argv that
    made it, ``exit_code`` its exit status (``smc_hil/exit_codes.py``), ``stderr`` the tail of
    what it printed there. The rest is read from the folder on first use.
    """

    kind: str
    dir: Path
    command: tuple[str, ...]
    exit_code: int
    stderr: str = ""
    metrics: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, folder: str | Path, kind: str | None = None, command: Iterable[str] = (),
             exit_code: int | None = None, stderr: str = "") -> Run:
        """A run read from ``folder`` (metrics.json); ``exit_code`` defaults to its outcome's."""
        folder = Path(folder)
        path = folder / "metrics.json"
        metrics = json.loads(path.read_text()) if path.is_file() else {}
        if exit_code is None:
            if not metrics:
                raise RunError(f"{folder}: no metrics.json (not a finished run folder)")
            exit_code = int(metrics["outcome"]["exit_code"])
        kind = kind or ("hil" if (folder / "run.toml").is_file() else "simulate")
        return cls(kind, folder, tuple(command), int(exit_code), stderr, metrics)

    # -- what the job said ---------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.dir.name

    @property
    def outcome(self) -> Mapping[str, Any]:
        """metrics.json's ``outcome`` (status, exit_code, reasons, converged, goals)."""
        return self.metrics.get("outcome", {"status": exit_codes.NAMES.get(self.exit_code,
                                                                           "failed"),
                                            "exit_code": self.exit_code, "reasons": [],
                                            "converged": False})

    @property
    def status(self) -> str:
        return exit_codes.NAMES.get(self.exit_code, "failed")

    @property
    def converged(self) -> bool:
        return bool(self.outcome.get("converged"))

    @property
    def reason(self) -> str:
        """Why the run ended as it did, in one line (the job's own ``smc-hil: ...`` line)."""
        lines = [ln.strip() for ln in self.stderr.splitlines() if ln.strip().startswith("smc-hil:")]
        if lines:
            return lines[-1]
        reasons = self.outcome.get("reasons") or []
        return f"{self.status}: {reasons[0]}" if reasons else self.status

    @property
    def timing(self) -> Mapping[str, Any]:
        return self.metrics.get("timing") or {}

    # -- its files -------------------------------------------------------------------------------
    @property
    def paths(self) -> dict[str, Path]:
        """The run's files that exist: metrics, result, plant, controller, trace, run_config,
        scenario, report (once made)."""
        names = {"metrics": "metrics.json", "result": "result.csv", "plant": "plant.csv",
                 "controller": "controller.csv", "trace": "trace.blf", "run_config": "run.toml",
                 "scenario": "scenario.toml", "report": "report.html"}
        return {k: self.dir / v for k, v in names.items() if (self.dir / v).exists()}

    @cached_property
    def config(self) -> dict[str, Any]:
        """run.toml as tables (HIL runs; ``{}`` for simulate)."""
        path = self.dir / "run.toml"
        return tomllib.loads(path.read_text()) if path.is_file() else {}

    @cached_property
    def scenario(self):
        """The scenario the run used, every override applied (``bridge.config.scenario.Scenario``)."""
        own = self.dir / "scenario.toml"
        if own.is_file():
            return load_scenario(str(own))
        return load_scenario(self.metrics["scenario_file"], self.metrics.get("overrides", []))

    @cached_property
    def series(self):
        """result.csv as a pandas DataFrame (row k: y(t_k) and the u_k that acted after it)."""
        import pandas as pd
        path = self.dir / "result.csv"
        if not path.is_file():
            raise RunError(f"{self.dir}: no result.csv ({self.reason})")
        return pd.read_csv(path)

    @cached_property
    def goals(self):
        """The scenario's ``[goals]`` judged on the series: ``bridge.core.goals.Outcome``
        (``converged``, ``reasons``, ``checks``: name, value, limit, unit, ok, text)."""
        # deferred: every pytest session loads this plugin (pytest11); numpy only when goals are judged
        from bridge.core.goals import evaluate
        return evaluate(self.series, self.scenario)

    @cached_property
    def trace(self) -> tuple[DecodedFrame, ...]:
        """trace.blf decoded with the run's DBC (frames the DBC does not know keep no signals)."""
        import can
        import cantools
        path = self.dir / "trace.blf"
        if not path.is_file():
            raise RunError(f"{self.dir}: no trace.blf ({self.kind} runs write none)")
        dbc = self.config.get("bus", {}).get("dbc") or self.metrics.get("dbc", "smc_hil.dbc")
        db = cantools.database.load_file(str(config_dir() / dbc))
        assert isinstance(db, cantools.database.can.Database)
        known = {m.frame_id: m for m in db.messages}
        frames = []
        for msg in can.BLFReader(str(path)):
            spec = known.get(msg.arbitration_id)
            signals = (spec.decode(bytes(msg.data), decode_choices=False)
                       if spec is not None and len(msg.data) >= spec.length else {})
            frames.append(DecodedFrame(msg.timestamp, msg.arbitration_id,
                                       spec.name if spec is not None else None,
                                       signals))  # type: ignore[arg-type]
        return tuple(frames)

    def report(self) -> Path:
        """DIR/report.html, made by ``smc-hil report DIR`` on first call."""
        path = self.dir / "report.html"
        if not path.is_file():
            proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "report", str(self.dir)],
                                  check=False, capture_output=True, text=True,
                                  timeout=DEFAULT_TIMEOUT_S)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or [""])[-1]
                raise RunError(f"smc-hil report {self.dir} exited {proc.returncode}: {last}")
        return path

    # -- figures ---------------------------------------------------------------------------------
    @property
    def period_s(self) -> float:
        """The control period tau [s]."""
        return 1.0 / float(self.metrics.get("rate_hz") or self.scenario.run["rate_hz"])

    def tracking_errors(self, window_s: float | None = None) -> dict[str, float]:
        """max |x - x_ref| (or |x|) per tracked quantity over the run's last ``window_s``
        (default goals.window_s) [its unit]; NaN when a sample of the window is missing."""
        window = self.window_s if window_s is None else window_s
        df = self.series
        last = df["time"] >= df["time"].iloc[-1] - window
        errors = {}
        for col, ref, _unit in TRACKED[self.scenario.family]:
            err = df[col][last] - (df[ref][last] if ref else 0.0)
            errors[col] = float("nan") if err.isna().any() else float(err.abs().max())
        return errors

    @property
    def window_s(self) -> float:
        return float(self.scenario.data["goals"]["window_s"])

    def convergence_time_s(self) -> float:
        """The first time [s] from which every goal's tolerance holds to the end of the run
        (``inf`` when none does)."""
        df, goals = self.series, self.scenario.data["goals"]
        ok = None
        for (col, ref, _unit), key in zip(TRACKED[self.scenario.family],
                                          _goal_keys(self.scenario.family)):
            err = (df[col] - (df[ref] if ref else 0.0)).abs()
            within = err <= goals[key]
            ok = within if ok is None else ok & within
        assert ok is not None
        bad = (~ok).to_numpy().nonzero()[0]
        if bad.size == 0:
            return float(df["time"].iloc[0])
        if bad[-1] == len(df) - 1:
            return math.inf
        return float(df["time"].iloc[bad[-1] + 1])

    def trapping_points(self) -> int:
        """Stick phases that begin on the way: after the motion started (first sample not
        stuck) and before the position first came within its tolerance of the reference (the
        dither of a mass at rest on its target is not on the way)."""
        df, goals = self.series, self.scenario.data["goals"]
        (col, ref, _unit), key = TRACKED[self.scenario.family][0], _goal_keys(self.scenario.family)[0]
        stuck = (df["stuck"] > 0.5).to_numpy()
        moving = (~stuck).nonzero()[0]
        near = ((df[col] - df[ref]).abs() <= goals[key]).to_numpy().nonzero()[0]
        if moving.size == 0:
            return 0
        end = near[near > moving[0]][0] if (near > moving[0]).any() else len(df)
        way = stuck[moving[0]:end]
        return int((way[1:] & ~way[:-1]).sum())

    def deadline_misses(self) -> dict[str, tuple[int, int]]:
        """Per side: (deadline misses, cycles) of a realtime run (empty in lockstep)."""
        misses = self.timing.get("deadline_misses_by_side") or {}
        cycles = self.timing.get("cycles_by_side") or {}
        return {side: (int(n), int(cycles.get(side, 0))) for side, n in misses.items()}

    @property
    def max_miss_fraction(self) -> float:
        """``timing.max_miss_fraction`` of the run's config (default 0.1 %)."""
        # deferred: every pytest session loads this plugin (pytest11); python-can, cantools only when asked
        from bridge.config.run_config import DEFAULT_MAX_MISS_FRACTION
        return float(self.config.get("timing", {}).get("max_miss_fraction",
                                                       DEFAULT_MAX_MISS_FRACTION))

    def sliding_peaks(self, after_s: float = DEFAULT_AFTER_S) -> dict[str, float]:
        """max |s_i| after ``after_s`` per sliding output [m/s for s1 and s, N.s for s2]."""
        df = self.series
        late = df["time"] > after_s
        return {col: float(df[col][late].abs().max())
                for col, _vm, _ch in SLIDING[self.scenario.family]}

    def chattering_bounds(self, factor: float = CHATTER_FACTOR) -> dict[str, float]:
        """Per sliding output: ``chattering_bound`` from the scenario's V_M, the run's period
        tau and the bounds F, G2 of metrics.json (``controller/bounds.py``)."""
        sub = self.scenario.data["suboptimal"]
        return {col: chattering_bound(self.metrics[f"{ch}_F"], self.metrics[f"{ch}_G2"],
                                      sub[vm], self.period_s, factor)
                for col, vm, ch in SLIDING[self.scenario.family]}

    def key_figures(self) -> dict[str, Any]:
        """What a JUnit report records of the run (plain str/int/float values)."""
        figures: dict[str, Any] = {"run": str(self.dir), "exit_code": self.exit_code,
                                   "status": self.status, "converged": self.converged}
        if self.exit_code != exit_codes.USER_ERROR and (self.dir / "result.csv").is_file():
            for col, err in self.tracking_errors().items():
                figures[f"max_abs_{col}_err_last_window"] = err
        for side, (n, cycles) in self.deadline_misses().items():
            figures[f"deadline_misses.{side}"] = f"{n}/{cycles}"
        if self.exit_code != exit_codes.OK:
            figures["reason"] = self.reason
        for key in ("trace", "report"):
            if key in self.paths:
                figures[key] = str(self.paths[key])
        return figures


@dataclass(frozen=True)
class DecodedFrame:
    """One frame of trace.blf: time stamp [s], CAN ID, DBC frame name (None: unknown) and its
    physical signal values."""

    timestamp: float
    arbitration_id: int
    name: str | None
    signals: Mapping[str, float]


def _goal_keys(family: str) -> tuple[str, ...]:
    return {"robot": ("q1_tol", "lambda_tol"), "drive": ("x1_tol", "x2_tol")}[family]


def chattering_bound(F: float, G2: float, V_M: float, tau_s: float,
                     factor: float = CHATTER_FACTOR) -> float:
    """Bound on |s| after the transient of a sampled second-order sliding mode [unit of s].

    Sampling with period tau leaves second-order sliding with |s| = O(tau^2) (Levant 1993);
    first-order sliding only O(tau). The constant here is the largest |s''| the sub-optimal law
    allows, A = F + G2 V_M (|phi| <= F, G <= G2, |v| <= V_M): s moves at most A (2 tau)^2 / 2 =
    2 A tau^2 from an extremum within two samples, 4 A tau^2 across one, so the bound is
    ``factor`` (default 4) A tau^2. Measured (lockstep HIL and simulate, cartesian at 1 kHz and
    10 kHz): max |s1| after 1 s = 0.79 A1 tau^2, max |s2| = 2.45 A2 tau^2 at both rates.
    """
    return factor * (F + G2 * V_M) * tau_s ** 2


# -- the criteria ----------------------------------------------------------------------------
def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _why(run: Run) -> str:
    """The run's own verdict, for a failure message: ``exit N: <its one line>``."""
    return f" [exit {run.exit_code}: {run.reason}]" if run.exit_code else " [exit 0]"


def assert_ran(run: Run) -> None:
    """The job ran to a verdict (no crash, no user error): exit status not 1 or 2."""
    assert run.exit_code not in (exit_codes.FAILED, exit_codes.USER_ERROR), \
        f"{run.name}: {run.reason} (exit {run.exit_code}, {' '.join(run.command)})"


def assert_converged(run: Run, within_s: float | None = None) -> None:
    """The scenario's ``[goals]`` were met over the last ``goals.window_s`` of the run (its
    outcome says converged), and, with ``within_s``, the convergence time (every tolerance held
    from then to the end) is at most ``within_s`` [s]."""
    assert_ran(run)
    goals = run.goals
    assert run.converged and goals.converged, \
        f"{run.name}: did not converge: {'; '.join(goals.reasons)}{_why(run)}"
    if within_s is not None:
        t_conv = run.convergence_time_s()
        assert t_conv <= within_s, (
            f"{run.name}: convergence time {_fmt(t_conv)} s > {within_s:g} s (every goal of "
            f"[goals] held from then to the end of the {_fmt(run.series['time'].iloc[-1])} s run)"
            + _why(run))


def assert_tracking(run: Run, q1_tol: float | None = None, lambda_tol: float | None = None,
                    window_s: float | None = None, x1_tol: float | None = None,
                    x2_tol: float | None = None) -> None:
    """Force and position tracking: max |q1 - q1_ref| <= ``q1_tol`` [m] and max |lambda -
    lambda_ref| <= ``lambda_tol`` [N] (one-DOF: |x1 - x1_ref| <= ``x1_tol`` [m], |x2| <=
    ``x2_tol`` [m/s]) over the run's last ``window_s`` [s]; each default is the scenario's
    ``[goals]`` value. No sample of the window may be missing."""
    assert_ran(run)
    goals = run.scenario.data["goals"]
    given = {"q1_tol": q1_tol, "lambda_tol": lambda_tol, "x1_tol": x1_tol, "x2_tol": x2_tol}
    window = run.window_s if window_s is None else window_s
    errors = run.tracking_errors(window)
    t_end = float(run.series["time"].iloc[-1])
    failed = []
    for (col, ref, unit), key in zip(TRACKED[run.scenario.family],
                                     _goal_keys(run.scenario.family)):
        tol = goals[key] if given[key] is None else given[key]
        assert tol is not None
        what = f"|{col} - {ref}|" if ref else f"|{col}|"
        err = errors[col]
        if not err <= tol:
            shown = "missing samples" if math.isnan(err) else f"{_fmt(err)} {unit}"
            failed.append(f"max {what} over the last {window:g} s ({_fmt(t_end - window)}-"
                          f"{_fmt(t_end)} s) is {shown} > {key} {tol:g} {unit}")
    assert not failed, f"{run.name}: " + "; ".join(failed) + _why(run)


def assert_no_safety_stop(run: Run) -> None:
    """Nothing went safe: no ``[safety]`` limit, watchdog, drive fault or quick stop (exit != 4)."""
    assert_ran(run)
    why = run.timing.get("plant_safe_reason") or run.timing.get("controller_stop_reason") \
        or run.metrics.get("safety_stop")
    assert run.exit_code != exit_codes.WENT_SAFE and not why, \
        f"{run.name}: went safe: {why or run.reason} (exit {run.exit_code})"


def assert_went_safe(run: Run, reason_contains: str = "") -> None:
    """The run went safe (exit 4), its one line naming ``reason_contains``."""
    assert run.exit_code == exit_codes.WENT_SAFE, \
        f"{run.name}: expected a safe stop (exit 4), got exit {run.exit_code}: {run.reason}"
    assert reason_contains in run.reason, \
        f"{run.name}: safe stop for another reason: {run.reason!r} lacks {reason_contains!r}"


def assert_trapping_points_at_most(run: Run, n: int = 1) -> None:
    """At most ``n`` trapping points (stick phases) on the way to the target (the paper's
    section 2 claims one at most for point-to-point motion)."""
    assert_ran(run)
    found = run.trapping_points()
    assert found <= n, (f"{run.name}: {found} trapping points on the way (from the start of "
                        f"the motion to the first arrival within tolerance) > {n}{_why(run)}")


def assert_deadlines(run: Run, max_miss_fraction: float | None = None) -> None:
    """Realtime deadlines: per side, deadline misses (late + skipped cycles) <=
    ``max_miss_fraction`` of its cycles over the whole run (default: the config's
    ``timing.max_miss_fraction``). A lockstep run has no deadlines and fails this criterion."""
    assert_ran(run)
    limit = run.max_miss_fraction if max_miss_fraction is None else max_miss_fraction
    mode = run.timing.get("mode")
    assert mode == "realtime", f"{run.name}: a {mode or run.kind} run has no deadlines to judge"
    misses = run.deadline_misses()
    assert misses, f"{run.name}: metrics.json counts no cycles per side (timing.cycles_by_side)"
    over = [f"{side}: {n} deadline misses in {cycles} cycles = {100 * n / max(cycles, 1):.3g} % "
            f"> {100 * limit:g} % allowed (timing.max_miss_fraction, whole run)"
            for side, (n, cycles) in misses.items() if n > limit * cycles]
    assert not over, f"{run.name}: " + "; ".join(over) + _why(run)


def assert_chattering_below(run: Run, s1_max: float | None = None, s2_max: float | None = None,
                            after_s: float = DEFAULT_AFTER_S, factor: float = CHATTER_FACTOR,
                            s_max: float | None = None) -> None:
    """Chattering bounded: max |s_i| after ``after_s`` [s] at most its bound -- ``s1_max``,
    ``s2_max`` (one-DOF ``s_max``) when given, else ``chattering_bound`` from the scenario's
    V_M and the period tau (``factor`` (F + G2 V_M) tau^2); the message says which."""
    assert_ran(run)
    peaks = run.sliding_peaks(after_s)
    derived = run.chattering_bounds(factor)
    given = {"s1": s1_max, "s2": s2_max, "s": s_max}
    failed = []
    for col, vm, ch in SLIDING[run.scenario.family]:
        if given[col] is not None:
            bound, which = given[col], f"{col}_max {given[col]:g} (given)"
        else:
            bound = derived[col]
            which = (f"{factor:g} (F + G2 V_M) tau^2 = {_fmt(bound)} (F {_fmt(run.metrics[ch + '_F'])}, "
                     f"G2 {_fmt(run.metrics[ch + '_G2'])}, suboptimal.{vm} "
                     f"{run.scenario.data['suboptimal'][vm]:g}, tau {run.period_s:g} s)")
        assert bound is not None
        if not peaks[col] <= bound:
            failed.append(f"max |{col}| after {after_s:g} s is {_fmt(peaks[col])} > {which}")
    assert not failed, f"{run.name}: " + "; ".join(failed) + _why(run)


# -- buses and runners -----------------------------------------------------------------------
def parse_bus(spec: str) -> list[str]:
    """``--hil-bus`` as ``--set`` items: ``embedded``, ``socketcan:vcan0``, ``pcan:PCAN_USBBUS1``
    (transport[:channel]) -> ``bus.transport=...``, ``bus.channel=...``."""
    transport, _, channel = spec.partition(":")
    # deferred: every pytest session loads this plugin (pytest11); python-can, cantools only when asked
    from bridge.can.transport import TRANSPORTS
    if transport not in TRANSPORTS:
        raise UserError(f"--hil-bus: value {spec!r}: unknown transport {transport!r} "
                        f"(allowed: {', '.join(TRANSPORTS)}, optionally :CHANNEL)")
    items = [f"bus.transport={transport}"]
    if channel:
        items.append(f"bus.channel={channel}")
    return items


def bus_absent(transport: str, channel: Any) -> str | None:
    """Why the bus ``transport``/``channel`` cannot be used here, or None when it can."""
    if transport in OWN_BUS:
        return None
    if transport == "socketcan":
        if not hasattr(socket, "AF_CAN"):
            return "socketcan: this Python/kernel has no AF_CAN socket family"
        try:
            with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
                sock.bind((str(channel),))
        except OSError as exc:
            return f"socketcan: cannot bind a CAN_RAW socket to {channel!r}: {exc.strerror or exc}"
        return None
    import can
    try:
        can.Bus(interface=transport, channel=channel).shutdown()
    except (can.CanError, OSError, ValueError, ImportError) as exc:  # no such bus here
        return f"{transport}: cannot open channel {channel!r}: {exc}"
    return None


@dataclass
class Runner:
    """Starts ``smc-hil hil`` (``kind="hil"``) or ``smc-hil simulate`` jobs in subprocesses.

    ``out`` is the folder of the run folders (one per distinct job), ``config`` the HIL config
    of calls that name none, ``bus_sets`` the ``--set`` items that aim every HIL run at another
    bus (``parse_bus``), ``cache`` the finished runs by their arguments (share one dict between
    runners to cache across them).
    """

    kind: str
    out: Path
    config: str | None = None
    bus_sets: tuple[str, ...] = ()
    cache: dict = field(default_factory=dict)
    timeout_s: float = DEFAULT_TIMEOUT_S

    def argv(self, config: str | None = None, set: Mapping[str, Any] | None = None,
             duration: float | None = None, scenario: str | None = None,
             controller: str | None = None, rate: float | None = None) -> list[str]:
        """The job's arguments after ``smc-hil`` (without --out)."""
        items = [f"{k}={_toml_value(v)}" for k, v in (set or {}).items()]
        if self.kind == "hil":
            args = ["hil"]
            cfg = config or self.config
            if cfg:
                args += ["--config", str(cfg)]
            items = [*self.bus_sets, *items]
            if scenario:
                items.insert(0, f"run.scenario={scenario}")
        else:
            if not scenario:
                raise RunError("sim.run: scenario= is required (a name under "
                               "hil_configs/scenarios/ or a .toml path)")
            args = ["simulate", "--scenario", scenario, "--no-progress"]
            if controller:
                args += ["--controller", controller]
            if rate is not None:
                args += ["--rate", f"{rate:g}"]
        for item in items:
            args += ["--set", item]
        if duration is not None:
            args += ["--duration", f"{duration:g}"]
        return args

    def needs_bus(self, config: str | None = None, set: Mapping[str, Any] | None = None,
                  duration: float | None = None, **_: Any) -> str | None:
        """Why this HIL job cannot run here (its bus is absent), or None."""
        if self.kind != "hil":
            return None
        # deferred: every pytest session loads this plugin (pytest11); python-can, cantools, FMPy only when asked
        from bridge.config.hil_config import load_hil_config
        items = [*self.bus_sets, *(f"{k}={_toml_value(v)}" for k, v in (set or {}).items())]
        cfg = load_hil_config(config or self.config, items, duration)
        return bus_absent(cfg["bus"]["transport"], cfg["bus"]["channel"])

    def run(self, config: str | None = None, set: Mapping[str, Any] | None = None,
            duration: float | None = None, scenario: str | None = None,
            controller: str | None = None, rate: float | None = None) -> Run:
        """Run the job (or return the cached run of the same arguments) and read its folder.

        A user error (exit 2) raises :class:`RunError` with the job's one line; every other
        exit status is returned in the Run for the criteria to judge.
        """
        args = self.argv(config, set, duration, scenario, controller, rate)
        key = (self.kind, tuple(args))
        if key in self.cache:
            return self.cache[key]
        label = scenario or (set or {}).get("run.scenario")
        out = self.out / _folder_name(self.kind, config or self.config, label, args)
        command = (sys.executable, "-m", "smc_hil.cli", *args, "--out", str(out))
        proc = subprocess.run(command, check=False, capture_output=True, text=True,
                              timeout=self.timeout_s,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
        tail = "\n".join(proc.stderr.strip().splitlines()[-20:])
        if proc.returncode == exit_codes.USER_ERROR:
            raise RunError(tail.splitlines()[-1] if tail else f"{' '.join(args)}: exit 2")
        out.mkdir(parents=True, exist_ok=True)  # a job that died at start made none
        (out / "smc-hil.stderr.txt").write_text(proc.stderr)
        run = Run.load(out, self.kind, command, proc.returncode, tail)
        self.cache[key] = run
        return run


def _toml_value(value: Any) -> str:
    """A Python value as ``--set`` text (bools lower case, strings bare)."""
    if isinstance(value, bool):
        return str(value).lower()
    return value if isinstance(value, str) else repr(value)


def _folder_name(kind: str, config: str | None, scenario: str | None, args: list[str]) -> str:
    label = Path(str(scenario)).stem if scenario else (Path(config).stem if config else "default")
    digest = hashlib.sha1("\0".join(args).encode()).hexdigest()[:10]
    return f"{kind}-{label}-{digest}"
