"""A batch of sweep runs inside one worker process: one row (dict) per run, never an exception.

The client ships a :class:`Payload` (the base scenario's text and the plant FMUs as bytes) to
every worker once; :func:`run_batch` writes it to files and unzips the FMUs the first time a
worker process sees it, and every later run loads the unzipped FMU in place. A run's scenario
is patched from the first point of the same override keys the process loaded
(:func:`scenario_of`), not parsed and checked whole again. One thread per worker process:
FMPy's loader changes the working directory.

A row holds the run's identity and swept values, every figure of ``metrics.json`` under its
name (nested dicts flattened with dots: ``channel.frames_lost``), and ``converged``,
``reaching_time_s``, ``chattering_*_N_per_s``, ``wall_s``, ``cpu_s`` (CPU time of the run's
thread: what the run cost, apart from the worker's Dask threads), ``worker``, ``error``. A run that
fails (FMU error, divergence, any exception) is a row whose ``error`` holds the text.
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import os
import pickle
import shutil
import socket
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from fmpy import extract

from bridge.analysis.results import SETTLE_S, compute_metrics
from bridge.can.fault_channel import FaultChannel, Faults
from bridge.config.scenario import Scenario, load_scenario, override_keys, patch_scenario
from bridge.plant.plant_map import fmu_key
from bridge.sim.compiled_loop import make_loop
from bridge.sim.simulate import ClosedLoop
from bridge.sweep.spec import Run
from smc_hil.config import load_toml

#: metrics.json entries that describe the base files, the same in every row.
NOT_FIGURES = ("scenario_file", "description")


@dataclass(frozen=True)
class Payload:
    """What every worker needs besides the code: base scenario (name, TOML text) and FMUs
    (``bridge.plant.plant_map.fmu_key`` ``"Model/fmi_version"`` -> bytes of the .fmu: built-in or
    the scenario's [plant_fmu] file)."""

    scenario_name: str
    scenario_text: str
    fmus: dict[str, bytes]
    #: The closed loop of the runs (``bridge.sim.compiled_loop.ENGINES``) and, for
    #: ``"compiled"``, the loop library of each plant model (model name -> bytes of the .so).
    loop: str = "python"
    libraries: dict[str, bytes] = field(default_factory=dict)

    @functools.cached_property
    def _digest(self) -> str:
        h = hashlib.sha256(self.scenario_text.encode())
        for key in sorted(self.fmus):
            h.update(key.encode() + self.fmus[key])
        for key in sorted(self.libraries):
            h.update(key.encode() + self.libraries[key])
        return h.hexdigest()[:16]

    def digest(self) -> str:
        """Hash of the content (computed once: every task of a worker asks for it)."""
        return self._digest


@dataclass(frozen=True)
class Task:
    """One run as the worker sees it (built by the engine from the spec): the run, its
    controller, its ``--set`` items and its [faults] (None: no channel)."""

    run: Run
    controller: str
    overrides: tuple[str, ...]
    faults: dict[str, Any] | None


class Diverged(Exception):
    """The run left the region the criteria allow."""


_FILES: dict[str, tuple[Path, dict[str, Path]]] = {}
#: The base scenario's parsed TOML by (file, mtime, size) (a run only adds overrides).
_BASE_RAW: dict[tuple[Path, int, int], dict] = {}
#: The base scenario loaded with each set of override keys, by (file, mtime, size, keys): the
#: template every later point of the same keys is patched from (``patch_scenario``).
_TEMPLATES: dict[tuple, Scenario] = {}
#: Templates kept per process at most (a spec has one set of keys; a long-lived worker of a
#: remote cluster sees many specs).
MAX_TEMPLATES = 64


def _materialize(payload: Payload) -> tuple[Path, dict[str, Path]]:
    """(scenario file, FMU files) of this payload, written once per worker process."""
    key = payload.digest()
    if key not in _FILES:
        root = Path(tempfile.mkdtemp(prefix=f"smc_sweep_{os.getpid()}_"))
        atexit.register(shutil.rmtree, root, True)
        scenario = root / f"{payload.scenario_name}.toml"
        scenario.write_text(payload.scenario_text)
        fmus = {}
        for name, blob in payload.fmus.items():   # unzipped once; every run loads it in place
            fmu = root / (name.replace("/", "_fmi") + ".fmu")
            fmu.write_bytes(blob)
            fmus[name] = Path(extract(str(fmu), str(root / fmu.stem)))
        _FILES[key] = (scenario, fmus)
    return _FILES[key]


_LIBRARIES: dict[str, dict[str, Path]] = {}


def _materialize_libraries(payload: Payload) -> dict[str, Path]:
    """The payload's loop libraries as files (plant model -> .so), written once per worker
    process next to its FMUs; each is loaded once (``compiled_loop.load_library``)."""
    key = payload.digest()
    if key not in _LIBRARIES:
        root = _materialize(payload)[0].parent
        paths = {}
        for model, blob in payload.libraries.items():
            paths[model] = root / f"libsmcloop_{model}.so"
            paths[model].write_bytes(blob)
        _LIBRARIES[key] = paths
    return _LIBRARIES[key]


#: Payloads installed in this process by digest (``bridge.sweep.plugin.PayloadPlugin``).
_INSTALLED: dict[str, Payload] = {}


def install(payload: Payload) -> None:
    """Make ``payload`` this worker process's, ready to run: its files written, FMUs unzipped,
    loop libraries written (a worker plugin calls this once per worker process, also on a
    worker that joins or restarts later; tasks then name it by :meth:`Payload.digest`)."""
    _materialize(payload)
    _materialize_libraries(payload)
    _INSTALLED[payload.digest()] = payload


def uninstall(digest: str) -> None:
    """Forget an installed payload (its bytes; the files stay until the process exits)."""
    _INSTALLED.pop(digest, None)


def run_installed(digest: str, tasks: list[Task], criteria: Mapping[str, Any]) -> bytes:
    """:func:`run_batch` of the payload installed under ``digest`` (:func:`install`), its rows
    packed (:func:`pack_rows`)."""
    payload = _INSTALLED.get(digest)
    if payload is None:
        raise LookupError(f"sweep payload {digest} is not installed in worker process "
                          f"{os.getpid()} (bridge.sweep.plugin.PayloadPlugin)")
    return pack_rows(run_batch(payload, tasks, criteria))


def pack_rows(rows: list[dict]) -> bytes:
    """A task's rows as one pickled blob, the result Dask carries to the client: a list of
    dicts it would size, check and serialize entry by entry (0.6 ms of CPU per task for one
    62-column row, measured with no-op tasks; as bytes 0.1 ms)."""
    return pickle.dumps(rows, protocol=pickle.HIGHEST_PROTOCOL)


def unpack_rows(blob: bytes) -> list[dict]:
    """The rows of :func:`pack_rows` (on the client)."""
    return pickle.loads(blob)


def run_batch(payload: Payload, tasks: list[Task], criteria: Mapping[str, Any]) -> list[dict]:
    """Run ``tasks`` one after the other; one row per task (see the module text)."""
    scenario, fmus = _materialize(payload)
    libraries = _materialize_libraries(payload)
    return [run_one(scenario, fmus, t, criteria, payload.loop, libraries) for t in tasks]


def identity(task: Task, scenario_name: str) -> dict:
    """The columns every row has, failed or not."""
    run = task.run
    return {"run_id": run.run_id, "scenario": scenario_name, "controller": task.controller,
            "seed": run.seed, "draw": run.draw, **run.values, "error": None,
            "converged": False, "worker": _worker_name(os.getpid())}


@functools.cache
def _worker_name(pid: int) -> str:
    """host:pid of this process (by pid: a forked child asks again)."""
    return f"{socket.gethostname()}:{pid}"


def run_one(scenario_path: Path, fmus: Mapping[str, Path], task: Task,
            criteria: Mapping[str, Any], loop_engine: str = "python",
            libraries: Mapping[str, Path] | None = None) -> dict:
    """One run: the closed loop of ``simulate`` (``loop_engine`` "compiled": the compiled loop
    where it applies; with the fault channel, the Python loop, if the task has faults), its
    metrics and convergence figures."""
    row = identity(task, scenario_path.stem)
    start, cpu_start = time.perf_counter(), time.thread_time()
    try:
        sc = scenario_of(scenario_path, task.overrides)
        loop = _loop(sc, task, fmus[fmu_key(sc)], loop_engine, libraries or {})
        loop.run()
        series = loop.valid_series()
        row.update(flatten({**compute_metrics(series), **loop.metadata(),
                            "outcome": loop.outcome().as_dict()}))
        row.update(convergence(series, row, criteria, sc.family))
        check_divergence(series, criteria)
    except Exception as exc:   # every failure is a row, never a failed sweep
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["converged"] = False
    row["wall_s"] = time.perf_counter() - start
    row["cpu_s"] = time.thread_time() - cpu_start
    return row


def _file_key(scenario_path: Path) -> tuple[Path, int, int]:
    st = Path(scenario_path).stat()
    return Path(scenario_path), st.st_mtime_ns, st.st_size


def _base_raw(scenario_path: Path) -> dict:
    """The scenario file's TOML, parsed once per worker process (a payload's file is written
    once; a file changed in place is parsed again). ``load_scenario`` only reads it."""
    key = _file_key(scenario_path)
    if key not in _BASE_RAW:
        _BASE_RAW[key] = load_toml(scenario_path)
    return _BASE_RAW[key]


def scenario_of(scenario_path: Path, overrides: tuple[str, ...]) -> Scenario:
    """``load_scenario(scenario_path, overrides)``: loaded for the first point of a set of
    override keys in this process, patched from it for every later one (``patch_scenario``:
    each new value checked against its field, then the cross-key rules; equal to the load,
    errors included)."""
    keys = override_keys(overrides)
    key = (*_file_key(scenario_path), keys)
    template = _TEMPLATES.get(key)
    if template is not None and "scenario.family" not in keys:
        return patch_scenario(template, overrides)
    sc = load_scenario(scenario_path, overrides, raw=_base_raw(scenario_path))
    if len(_TEMPLATES) >= MAX_TEMPLATES:
        _TEMPLATES.clear()
    _TEMPLATES[key] = sc        # a point that fails to load is no template
    return sc


def _loop(sc, task: Task, fmu_path: Path, loop_engine: str, libraries: Mapping[str, Path]):
    """The run's loop: a bus channel ([faults]) is the Python loop's, so it runs there."""
    if task.faults is None:
        return make_loop(sc, task.controller, loop_engine, libraries.get(sc.model),
                         fmu_path=fmu_path)
    loop = ClosedLoop(sc, task.controller, fmu_path=fmu_path)
    loop.channel = _channel(task, loop.controller)
    if loop_engine == "compiled":
        loop.engine_fallback = "a bus channel ([faults])"
    return loop


def _channel(task: Task, controller) -> FaultChannel:
    return FaultChannel(Faults(**task.faults), controller, np.random.default_rng(task.run.seed))


def flatten(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """metrics.json entries as columns: nested dicts become dotted names, lists stay lists."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        if key in NOT_FIGURES:
            continue
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _position(series: Mapping[str, np.ndarray]) -> str:
    return "q1" if "q1" in series else "x1"


def check_divergence(series: Mapping[str, np.ndarray], criteria: Mapping[str, Any]) -> None:
    """Raise :class:`Diverged` if the position is not finite or leaves +-divergence_abs."""
    pos = _position(series)
    x, limit = np.asarray(series[pos]), criteria["divergence_abs"]
    inside = np.abs(x) <= limit             # NaN and inf count as outside
    if inside.all():                        # the usual case: two passes, no index search
        return
    i = int(np.argmin(inside))              # the first sample outside
    t = np.asarray(series["time"])
    raise Diverged(f"|{pos}| = {abs(x[i]):.6g} m > criteria.divergence_abs = {limit} m "
                   f"at t = {t[i]:.6g} s")


def convergence(series: Mapping[str, np.ndarray], metrics: Mapping[str, Any],
                criteria: Mapping[str, Any], family: str) -> dict:
    """converged, reaching time [s] and chattering [N/s] of one run."""
    pos = _position(series)
    errs = [(metrics.get(f"max_abs_{pos}_err_last_1s"), criteria["position_tol_m"])]
    if family == "robot":
        errs.append((metrics.get("max_abs_lambda_err_last_1s"), criteria["force_tol_N"]))
    out = {"converged": all(e is not None and e <= tol for e, tol in errs),
           "reaching_time_s": reaching_time(series, criteria["reach_tol"])}
    out.update(chattering(series))
    return out


def reaching_time(series: Mapping[str, np.ndarray], tolerances) -> float | None:
    """First t after which every sliding output stays within its tolerance; None if the last
    sample is outside (not reached)."""
    names = ("s1", "s2") if "s1" in series else ("s",)
    t = np.asarray(series["time"])
    if not t.size:
        return None
    last_out = -1                           # the last sample outside any tolerance
    for name, tol in zip(names, tolerances):
        inside = np.abs(np.asarray(series[name])) <= tol    # NaN counts as outside
        if not inside.all():
            last_out = max(last_out, t.size - 1 - int(np.argmin(inside[::-1])))
    if last_out == t.size - 1:
        return None
    return float(t[last_out + 1])


def last_window(t: np.ndarray, seconds: float) -> int:
    """Index of the first sample of the last ``seconds`` of ``t`` (ascending: a loop's rows):
    ``t[i:]`` is ``t[t >= t[-1] - seconds]`` without a mask or a copy."""
    return int(np.searchsorted(t, t[-1] - seconds, side="left")) if t.size else 0


def chattering(series: Mapping[str, np.ndarray]) -> dict[str, float | None]:
    """Total variation of each command over the last SETTLE_S seconds per second [N/s] (a
    smooth command of a second-order law stays small; a first-order law's switching does
    not), and their maximum."""
    t = np.asarray(series["time"])
    i = last_window(t, SETTLE_S)
    span = float(t[-1] - t[i]) if t.size - i > 1 else 0.0
    cmds = ("u1", "u2") if "u1" in series else ("u",)
    out: dict[str, float | None] = {}
    for u in cmds:
        tv = float(np.sum(np.abs(np.diff(np.asarray(series[u])[i:]))))
        out[f"chattering_{u}_N_per_s"] = tv / span if span > 0 else None
    values = [v for v in out.values() if v is not None]
    out["chattering_N_per_s"] = max(values) if values else None
    return out
