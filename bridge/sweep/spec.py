"""A sweep spec (``hil_configs/sweeps/*.toml``) checked into a list of runs.

Tables of a spec::

    [sweep]     scenario (name or path), controller (optional), seed, draws (Monte Carlo
                draws per grid point)
    [fixed]     scenario values set for every run, nested as in the scenario
                ([fixed.scenario] duration_s = 1.5)
    [axes."KEY"] one table per axis; KEY is any key ``--set`` accepts, ``controller``, or
                ``faults.NAME``. Exactly one of
                  values = [...]                     a list (any kind of key)
                  linspace = [start, stop, num]      num evenly spaced values
                  logspace = [start, stop, num]      num values evenly spaced in log (start > 0)
                  uniform = [low, high]              one draw per Monte Carlo draw
                  normal = [mean, std]
                  lognormal = [median, sigma]        exp(N(ln median, sigma))
                and optionally ``log = true`` (plot on a log axis; default for logspace and
                lognormal) and ``also = ["KEY2", ...]`` (the same value also set on these keys,
                e.g. plant.mu_s with plant.mu)
    [criteria]  what counts as converged (tolerances, divergence limit)
    [faults]    optional: the bus between plant and controller (bridge/can/fault_channel.py);
                without it a run is exactly ``smc-hil simulate`` at the same values
    [engine]    optional: overrides of hil_configs/sweeps/engine.toml (task sizing)

Runs: the product of the grid axes (in spec order, the last one fastest) times ``draws``. The
random axes are drawn once, ``draws`` values each, from a generator seeded by (seed, KEY), and
the same draws are used at every grid point (common random numbers: grid points compare on
the same plants). Draw d of every grid point also shares the run seed of the fault channel.
``run_id`` = grid index * draws + d. So the same spec gives the same runs on any cluster.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bridge.config.hil_config import SCHEMA as HIL
from bridge.config.scenario import CONTROLLER_KINDS, load_scenario
from smc_hil import CONFIG_DIR
from smc_hil.config import Field, check, check_value, load_toml, lookup_field
from smc_hil.errors import ConfigError

SWEEP_DIR = CONFIG_DIR / "sweeps"
ENGINE_DEFAULTS = SWEEP_DIR / "engine.toml"
GRIDS = ("values", "linspace", "logspace")
DRAWS = ("uniform", "normal", "lognormal")
CONTROLLER_KEY = "controller"
FAULTS_PREFIX = "faults."

SWEEP = {
    "scenario": Field(str, doc="base scenario: name under hil_configs/scenarios/ or a path"),
    "controller": Field(str, optional=True, doc="controller kind (default: the scenario's)"),
    "seed": Field(int, lo=0, hi=2**32 - 1, doc="seed of every draw and fault"),
    "draws": Field(int, lo=1, hi=1_000_000, doc="Monte Carlo draws per grid point"),
}
CRITERIA = {
    "position_tol_m": Field(float, lo=0.0, lo_open=True, unit="m",
                            doc="converged: max |q1 - q1d| (x1 - x_ref) over the last second"),
    "force_tol_N": Field(float, lo=0.0, lo_open=True, unit="N",
                         doc="converged: max |lambda - lambda_d| over the last second (robot)"),
    "reach_tol": Field(list, lo=0.0, lo_open=True,
                       doc="reaching time: every |s_i| stays below its entry (s1, s2 or s)"),
    "divergence_abs": Field(float, lo=0.0, lo_open=True, unit="m",
                            doc="a run whose |q1| (|x1|) exceeds this failed: diverged"),
}
ENGINE = {
    "task_overhead_s": Field(float, lo=0.0, lo_open=True, unit="s",
                             doc="Dask cost of one task: scheduling, transfer, Parquet write"),
    "step_cost_s": Field(float, lo=0.0, lo_open=True, unit="s",
                         doc="cost of one control step of a run in the Python loop (sizes the "
                         "batches)"),
    "compiled_step_cost_s": Field(float, lo=0.0, lo_open=True, unit="s",
                                  doc="cost of one control step in the compiled loop"),
    "loop": Field(str, choices=("compiled", "python"),
                  doc="closed loop of the runs (bridge/sim/compiled_loop.py; [faults] runs take "
                  "the Python loop)"),
    "max_overhead": Field(float, lo=0.0, hi=1.0, lo_open=True,
                          doc="task overhead allowed, fraction of a task's run time (sizes "
                          "the smallest task: task_overhead_s / max_overhead)"),
    "guided_split": Field(int, lo=1, doc="a task takes 1 / (guided_split x workers) of the "
                          "run time not yet in a task (the tail shrinks with the tasks)"),
    "max_task_s": Field(float, lo=0.0, lo_open=True, unit="s",
                        doc="largest task (progress, Ctrl-C and a lost worker lose less)"),
    "runs_per_task": Field(int, lo=1, optional=True, doc="fixed batch size (default: sized)"),
    "rows_per_part": Field(int, lo=1, doc="rows per Parquet part written on the client"),
    "part_interval_s": Field(float, lo=0.0, unit="s",
                             doc="a part is written at least this often (rows kept fewer)"),
    "collect_interval_s": Field(float, lo=0.0, unit="s",
                                doc="the client gathers finished tasks at most this often while "
                                "more tasks are left than workers (0: at once)"),
}
TOP = ("sweep", "fixed", "axes", "criteria", "faults", "engine")


def fault_schema() -> dict[str, Field]:
    """The [faults] table: fault probabilities and the watchdogs of the HIL config's schema."""
    prob = dict(lo=0.0, hi=1.0, hi_open=True)
    return {
        "loss_probability": Field(float, **prob, doc="each frame is lost"),
        "corrupt_probability": Field(float, **prob, doc="each frame gets one bit flipped"),
        "delay_cycles": Field(int, lo=0, hi=100, unit="cycles",
                              doc="measurement frames arrive this many cycles late"),
        "command_jitter": Field(float, **prob, doc="a command misses its boundary by a cycle"),
        **HIL["watchdog"],
        "command_max_age_cycles": dataclasses.replace(HIL["timing"]["command_max_age_cycles"],
                                                      optional=False),
    }


@dataclass(frozen=True)
class Axis:
    """One swept key: its grid values, or its ``draws`` Monte Carlo values."""

    key: str
    kind: str
    values: tuple
    log: bool
    also: tuple[str, ...] = ()

    @property
    def random(self) -> bool:
        return self.kind in DRAWS


@dataclass(frozen=True)
class Run:
    """One closed-loop run of a sweep."""

    run_id: int
    draw: int
    seed: int
    values: dict[str, Any]


@dataclass(frozen=True)
class Spec:
    """A checked sweep spec; :meth:`runs` lists its runs."""

    source: str
    scenario: str
    family: str
    controller: str
    seed: int
    draws: int
    fixed: dict[str, Any]
    axes: tuple[Axis, ...]
    criteria: dict[str, Any]
    faults: dict[str, Any] | None
    engine: dict[str, Any]
    digest: str

    @property
    def grid_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if not a.random)

    @property
    def random_axes(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.random)

    @property
    def n_runs(self) -> int:
        return math.prod(len(a.values) for a in self.grid_axes) * self.draws

    def runs(self) -> Iterator[Run]:
        """Every run, in run_id order."""
        seeds = [draw_seed(self.seed, d) for d in range(self.draws)]
        grids = itertools.product(*(a.values for a in self.grid_axes))
        for g, point in enumerate(grids):
            base = dict(zip((a.key for a in self.grid_axes), point))
            for d in range(self.draws):
                values = {**base, **{a.key: a.values[d] for a in self.random_axes}}
                yield Run(g * self.draws + d, d, seeds[d], values)

    def controller_of(self, run: Run) -> str:
        return run.values.get(CONTROLLER_KEY, self.controller)

    def overrides(self, run: Run) -> list[str]:
        """The run's ``--set`` items for ``load_scenario``: fixed values, then its axes."""
        items = [set_item(k, v) for k, v in self.fixed.items()]
        for axis in self.axes:
            if axis.key == CONTROLLER_KEY or axis.key.startswith(FAULTS_PREFIX):
                continue
            items += [set_item(k, run.values[axis.key]) for k in (axis.key, *axis.also)]
        return items

    def faults_of(self, run: Run) -> dict[str, Any] | None:
        """The [faults] table with this run's fault axes applied (None: no channel)."""
        if self.faults is None:
            return None
        over = {k[len(FAULTS_PREFIX):]: v for k, v in run.values.items()
                if k.startswith(FAULTS_PREFIX)}
        return {**self.faults, **over}

    def log_axes(self) -> dict[str, bool]:
        return {a.key: a.log for a in self.axes}


def draw_seed(seed: int, draw: int) -> int:
    """Seed of Monte Carlo draw ``draw`` (the fault channel's generator), 32 bits."""
    return int(np.random.SeedSequence([seed, draw]).generate_state(1, np.uint32)[0])


def set_item(key: str, value: Any) -> str:
    """``key=value`` in the TOML literal syntax ``--set`` parses (floats round-trip exactly)."""
    if isinstance(value, bool):
        return f"{key}={'true' if value else 'false'}"
    if isinstance(value, str):
        return f"{key}={json.dumps(value)}"
    return f"{key}={value!r}"


# ---------------------------------------------------------------------------------------------
# Loading


def load_spec(path: str | Path) -> Spec:
    """Read and check a sweep spec; any mistake is one :class:`ConfigError` (file, key, value,
    what is allowed), raised before anything runs."""
    source = str(path)
    raw = load_toml(path)
    _no_unknown(raw, TOP, source, "")
    sweep = check(raw.get("sweep", {}), SWEEP, source, "sweep.")
    fixed = _flatten(raw.get("fixed", {}))
    base = load_scenario(sweep["scenario"], [(f"{source} [fixed]", set_item(k, v))
                                             for k, v in fixed.items()])
    controller = sweep.get("controller", base.run["controller"])
    check_value(controller, Field(str, choices=CONTROLLER_KINDS), source, "sweep.controller")
    faults = _faults(raw, base.family, source)
    fields = {CONTROLLER_KEY: Field(str, choices=CONTROLLER_KINDS)}
    axes = tuple(_axis(key, table, sweep, base.schema, fields, faults, source)
                 for key, table in _table(raw, "axes", source).items())
    criteria = check(raw.get("criteria", {}), CRITERIA, source, "criteria.")
    n_sliding = 2 if base.family == "robot" else 1
    if len(criteria["reach_tol"]) != n_sliding:
        raise ConfigError(source, "criteria.reach_tol", f"value {criteria['reach_tol']} has "
                          f"{len(criteria['reach_tol'])} entries",
                          f"{n_sliding} (one per sliding output of a {base.family} scenario)")
    _no_renamed(raw.get("engine", {}), source, "engine.")
    engine = check({**load_toml(ENGINE_DEFAULTS).get("engine", {}), **raw.get("engine", {})},
                   ENGINE, source, "engine.")
    spec = Spec(source, sweep["scenario"], base.family, controller, sweep["seed"], sweep["draws"],
                fixed, axes, criteria, faults, engine, _digest(raw))
    _check_random(spec, source)
    _check_corners(spec, load_scenario, source)
    return spec


#: Keys of ``[engine]`` that are gone, and what took their place.
RENAMED_ENGINE_KEYS = {"min_tasks_per_worker": "engine.guided_split and engine.max_task_s (tasks "
                                               "shrink from the first to the last; hil_configs/sweeps/engine.toml)"}


def _no_renamed(table: dict, source: str, prefix: str) -> None:
    for old, new in RENAMED_ENGINE_KEYS.items():
        if isinstance(table, dict) and old in table:
            raise ConfigError(source, prefix + old, f"this key was replaced by {new}")


def _no_unknown(table: dict, allowed: tuple, source: str, prefix: str) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ConfigError(source, prefix + unknown[0], "unknown key", ", ".join(allowed))


def _table(raw: dict, name: str, source: str) -> dict:
    table = raw.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(source, name, f"expected a table, got {table!r}")
    return table


def _flatten(table: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _faults(raw: dict, family: str, source: str) -> dict | None:
    if "faults" not in raw:
        return None
    if family != "robot":
        raise ConfigError(source, "faults", f"the DBC carries the robot's frames only, not a "
                          f"{family} scenario's", "a robot scenario (mass, cartesian, ...)")
    return check(raw["faults"], fault_schema(), source, "faults.")


def _axis(key: str, table: Any, sweep: dict, schema: dict, fields: dict, faults: dict | None,
          source: str) -> Axis:
    where = f"axes.{key}"
    if not isinstance(table, dict):
        raise ConfigError(source, where, f"expected a table, got {table!r}", " | ".join(GRIDS + DRAWS))
    _no_unknown(table, GRIDS + DRAWS + ("log", "also"), source, where + ".")
    kinds = [k for k in GRIDS + DRAWS if k in table]
    if len(kinds) != 1:
        raise ConfigError(source, where, f"has {len(kinds)} of values/linspace/logspace/"
                          f"uniform/normal/lognormal", "exactly one")
    kind = kinds[0]
    field = _axis_field(key, schema, fields, faults, source, where)
    if kind != "values" and field.kind is not float:
        raise ConfigError(source, f"{where}.{kind}", f"{key} is {field.kind.__name__}, "
                          "ranges and draws need a float key", "values = [...]")
    values = (_grid(table[kind], kind, source, f"{where}.{kind}") if kind in GRIDS
              else _draws(table[kind], kind, key, sweep, source, f"{where}.{kind}"))
    for i, value in enumerate(values):
        check_value(value, field, source, f"{where} ({kind} value {i})")
    also = tuple(table.get("also", ()))
    for other in also:
        check_value(values[0], _axis_field(other, schema, {}, None, source, f"{where}.also"),
                    source, f"{where}.also {other}")
    log = table.get("log", kind in ("logspace", "lognormal"))
    if not isinstance(log, bool):
        raise ConfigError(source, f"{where}.log", f"value {log!r} is not a bool", "true, false")
    if log and any(not isinstance(v, (int, float)) or v <= 0 for v in values):
        raise ConfigError(source, f"{where}.log", "a log axis needs values > 0", "log = false")
    return Axis(key, kind, tuple(values), log, also)


def _axis_field(key: str, schema: dict, fields: dict, faults: dict | None, source: str,
                where: str) -> Field:
    if key in fields:
        return fields[key]
    if key.startswith(FAULTS_PREFIX):
        if faults is None:
            raise ConfigError(source, where, "a fault axis needs a [faults] table",
                              ", ".join(fault_schema()))
        return lookup_field(fault_schema(), key[len(FAULTS_PREFIX):], f"{source} [{where}]")
    return lookup_field(schema, key, f"{source} [{where}]")


def _numbers(value: Any, n: int, source: str, key: str) -> list[float]:
    if (not isinstance(value, list) or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise ConfigError(source, key, f"value {value!r} is not a list of {n} numbers")
    return [float(v) for v in value]


def _grid(value: Any, kind: str, source: str, key: str) -> list:
    if kind == "values":
        if not isinstance(value, list) or not value:
            raise ConfigError(source, key, f"value {value!r} is not a non-empty list")
        if len(set(map(repr, value))) != len(value):
            raise ConfigError(source, key, f"value {value!r} repeats a value", "distinct values")
        return list(value)
    start, stop, num = _numbers(value, 3, source, key)
    if num < 1 or num != int(num):
        raise ConfigError(source, key, f"num = {num!r} is not a whole number >= 1")
    if kind == "logspace" and (start <= 0 or stop <= 0):
        raise ConfigError(source, key, f"value {value!r} has a bound <= 0", "start, stop > 0")
    make = np.linspace if kind == "linspace" else np.geomspace
    return [float(v) for v in make(start, stop, int(num))]


def _draws(value: Any, kind: str, key: str, sweep: dict, source: str, where: str) -> list[float]:
    a, b = _numbers(value, 2, source, where)
    if kind == "uniform" and not a < b:
        raise ConfigError(source, where, f"low {a!r} is not below high {b!r}")
    if kind != "uniform" and b < 0:
        raise ConfigError(source, where, f"spread {b!r} is negative", ">= 0")
    if kind == "lognormal" and a <= 0:
        raise ConfigError(source, where, f"median {a!r} is not > 0")
    rng = np.random.default_rng([sweep["seed"], zlib.crc32(key.encode())])
    n = sweep["draws"]
    draws = {"uniform": lambda: rng.uniform(a, b, n), "normal": lambda: rng.normal(a, b, n),
             "lognormal": lambda: rng.lognormal(math.log(a), b, n)}[kind]()
    return [float(v) for v in draws]


def _check_random(spec: Spec, source: str) -> None:
    keys = [a.key for a in spec.axes]
    for a in spec.axes:
        clash = sorted(set(a.also) & (set(keys) | set(spec.fixed)))
        if keys.count(a.key) > 1 or clash:
            raise ConfigError(source, f"axes.{a.key}", f"{clash[0] if clash else a.key} is set "
                              "twice", "each key in one place")
    if spec.draws > 1 and not spec.random_axes and spec.faults is None:
        raise ConfigError(source, "sweep.draws", f"value {spec.draws}: without random axes or "
                          "[faults] every draw is the same run", "1")
    if spec.random_axes and spec.draws < 2:
        raise ConfigError(source, "sweep.draws", f"value {spec.draws} with random axes "
                          f"({spec.random_axes[0].key})", ">= 2")


def _check_corners(spec: Spec, load_scenario, source: str) -> None:
    """Load the scenario at the first and last run (cross-key rules such as limits)."""
    runs = list(itertools.islice(spec.runs(), 1))
    if spec.n_runs > 1:
        last = {a.key: a.values[-1] for a in spec.axes}
        runs.append(Run(spec.n_runs - 1, spec.draws - 1, 0, last))
    for run in runs:
        load_scenario(spec.scenario, [(f"{source} [axes]", i) for i in spec.overrides(run)])


def _digest(raw: dict) -> str:
    """Hash of the spec's content (not its comments): a resumed sweep must be the same one."""
    text = json.dumps(raw, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
