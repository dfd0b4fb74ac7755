"""The closed loop of ``simulate`` stepped in C: ``smc-hil simulate --engine compiled`` and the
sweep workers.

Plant model and SmcController law (the C code inside both FMUs, without the FMI shims) are
linked into one shared library per plant model (``fmu_src.build.ensure_loop_library``,
fmu_src/c/loop/); one ctypes call runs a whole run and fills preallocated numpy columns.
:class:`CompiledLoop` is a :class:`bridge.sim.closed_loop.ClosedLoop` whose ``run`` is that call,
so metadata, outcome and series are the Python loop's, row for row (the C law equals the
Python laws bit for bit, tests/system/test_controller_fmu.py; tests/system/test_compiled_loop.py proves the
two loops equal).

A progress bar (``run(progress=True)``, ``simulate --engine compiled``) costs the loop nothing:
the C call runs in a thread of its own (ctypes lets go of the GIL), and this thread reads how
far it got from the series itself -- the time column is NaN until the C loop writes row k, in
order -- every ``PROGRESS_POLL_S``. The C loop is never interrupted for it.

What the compiled loop does not do (:func:`unsupported` names it, :func:`make_loop` then runs
the Python loop): quantization hooks (the CAN codec's), a bus channel (a sweep's [faults]),
a [safety] table, a [plant_fmu] (a foreign FMU has no C sources here), ``first_exchange =
"zero"``, and a controller whose signals the SmcController does not output. An actuation
phase (``actuation_phase``) is stepped in C as in the Python loop (LoopSpec ``phase``).

>>> from bridge.config.scenario import load_scenario
>>> loop = make_loop(load_scenario("cartesian"), engine="compiled")    # doctest: +SKIP
>>> series = loop.run()                                                 # doctest: +SKIP
"""

from __future__ import annotations

import ctypes
import functools
import math
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as wait_for

import numpy as np

from bridge.plant.fmu_plant import PlantError
from bridge.sim.closed_loop import ClosedLoop, progress_bar
from fmu_src.build import ensure_loop_library
from fmu_src.controller_map import WIRING, controller_params
from fmu_src.variables import MODELS, SMC_CONTROLLER
from smc_hil.errors import UserError

#: ``simulate --engine``: the Python loop (the reference, default) or this one.
ENGINES = ("python", "compiled")
_ERROR_SIZE = 2048
#: How often the progress bar reads how far the C loop got [s] (module text).
PROGRESS_POLL_S = 0.1


class NeedsPython(UserError):
    """The run needs a feature of the Python loop only; ``reason`` names it."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class _Side(ctypes.Structure):
    _fields_ = [("par_vr", ctypes.POINTER(ctypes.c_uint)), ("par", ctypes.POINTER(ctypes.c_double)),
                ("n_par", ctypes.c_size_t), ("in_vr", ctypes.POINTER(ctypes.c_uint)),
                ("n_in", ctypes.c_size_t), ("out_vr", ctypes.POINTER(ctypes.c_uint)),
                ("n_out", ctypes.c_size_t)]


class _Spec(ctypes.Structure):
    """fmu_src/c/loop/loop.h LoopSpec, field for field."""
    _fields_ = [("plant", _Side), ("ctl", _Side), ("ctl_in_src", ctypes.POINTER(ctypes.c_int)),
                ("n_cmd", ctypes.c_size_t), ("n_steps", ctypes.c_long), ("dt", ctypes.c_double),
                ("parallel", ctypes.c_int), ("series", ctypes.POINTER(ctypes.c_double)),
                ("error", ctypes.c_char_p), ("error_size", ctypes.c_size_t),
                ("phase", ctypes.c_double)]


@functools.cache
def load_library(path: str) -> ctypes.CDLL:
    """The loop library at ``path``, loaded once per process (a sweep worker keeps it warm)."""
    lib = ctypes.CDLL(path)
    lib.smcLoopRun.argtypes = [ctypes.POINTER(_Spec)]
    lib.smcLoopRun.restype = ctypes.c_long
    return lib


def unsupported(loop: ClosedLoop) -> str | None:
    """Why ``loop`` (a configured Python loop) needs the Python engine; None: it does not."""
    sc = loop.scenario
    reasons = [(loop.quantize_meas is not None or loop.quantize_cmd is not None,
                "quantization hooks"),
               (loop.channel is not None, "a bus channel ([faults])"),
               (bool(loop.safety), "a [safety] table"),
               (sc.plant_fmu is not None, "a [plant_fmu]"),
               (loop.first_exchange != "outputs", f"first exchange {loop.first_exchange!r}")]
    sigs = set(WIRING[sc.family][2].values())
    missing = [s for s in loop.signals if s not in sigs]
    reasons.append((bool(missing), f"controller signals {', '.join(missing)}"))
    return next((why for bad, why in reasons if bad), None)


def _uints(values) -> ctypes.Array:
    return (ctypes.c_uint * len(values))(*values)


def _doubles(values) -> ctypes.Array:
    return (ctypes.c_double * len(values))(*values)


class CompiledLoop(ClosedLoop):
    """A :class:`ClosedLoop` run by the compiled library (same arguments; the module text
    lists what it refuses: a UserError naming it, :func:`make_loop` falls back instead).

    ``library`` : the loop library to load (default: the cached build of ``fmu_src.build``;
    a sweep worker passes its copy)."""

    engine = "compiled"

    def __init__(self, *args, library=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        why = unsupported(self)
        if why is not None:
            raise NeedsPython(f"--engine compiled: {why} needs the Python loop (--engine python)",
                              why)
        self.library = library

    def run(self, progress: bool = False) -> dict[str, np.ndarray]:
        """Run the loop in one C call; return the series (``self.n`` rows valid). A side that
        refuses its parameters or a step raises PlantError with its log line."""
        start = time.perf_counter()
        names = ("time",) + self.outputs + self.commands + self.signals
        block = np.full((len(names), self.steps + 1), np.nan)
        self.series = dict(zip(names, block))
        spec, keep = self._spec(block)
        if progress:
            self._run_with_bar(spec, block[0])
        else:
            self.n = self._call(spec)
        self.wall_time_s = time.perf_counter() - start
        error = spec.error.decode(errors="replace")
        del keep
        if error:
            raise PlantError(f"compiled loop ({self.scenario.model}): {error}")
        return self.series

    def _call(self, spec: _Spec) -> int:
        return int(self._library().smcLoopRun(ctypes.byref(spec)))

    def _run_with_bar(self, spec: _Spec, times: np.ndarray) -> None:
        """The C call in a thread while this one moves the bar to the rows written so far.
        Ctrl-C cannot stop the C call: the run is then waited for, its rows kept (``self.n``),
        and the KeyboardInterrupt raised."""
        with ThreadPoolExecutor(1, thread_name_prefix="compiled-loop") as pool, \
                progress_bar(self.steps + 1, True) as bar:
            call = pool.submit(self._call, spec)
            try:
                while wait_for([call], PROGRESS_POLL_S).not_done:
                    bar.update(rows_written(times) - bar.n)
            finally:
                self.n = call.result()
            bar.update(self.n - bar.n)

    def _library(self) -> ctypes.CDLL:
        if self.library is None:
            self.library = ensure_loop_library(self.scenario.model)
        return load_library(str(self.library))

    def _spec(self, block: np.ndarray) -> tuple[_Spec, list]:
        """The LoopSpec of this run and the ctypes arrays it points into (kept alive)."""
        sc = self.scenario
        pvr, cvr = MODELS[sc.model].by_name(), SMC_CONTROLLER.by_name()
        meas, cmds, sigs = WIRING[sc.family]
        cmd_out = {c: o for o, c in cmds.items()}
        sig_out = {s: o for o, s in sigs.items()}
        pparams, cparams = sc.fmu_params(), controller_params(sc, self.kind)
        ctl_in = [(fmu_in, (self.outputs.index(m) if m in self.outputs
                            else -1 - self.commands.index(m))) for m, fmu_in in meas.items()]
        keep = [_uints([pvr[n].vr for n in pparams]), _doubles(list(pparams.values())),
                _uints([pvr[c].vr for c in self.commands]), _uints([pvr[o].vr for o in self.outputs]),
                _uints([cvr[n].vr for n in cparams]), _doubles(list(cparams.values())),
                _uints([cvr[i].vr for i, _ in ctl_in]),
                _uints([cvr[cmd_out[c]].vr for c in self.commands]
                       + [cvr[sig_out[s]].vr for s in self.signals]),
                (ctypes.c_int * len(ctl_in))(*[src for _, src in ctl_in]),
                ctypes.create_string_buffer(_ERROR_SIZE)]
        plant = _Side(keep[0], keep[1], len(pparams), keep[2], len(self.commands), keep[3],
                      len(self.outputs))
        ctl = _Side(keep[4], keep[5], len(cparams), keep[6], len(ctl_in), keep[7],
                    len(self.commands) + len(self.signals))
        spec = _Spec(plant, ctl, keep[8], len(self.commands), self.steps, self.dt,
                     int(self.coupling == "parallel"),
                     block.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                     ctypes.cast(keep[9], ctypes.c_char_p), _ERROR_SIZE, self.actuation_phase)
        return spec, keep


def rows_written(times: np.ndarray) -> int:
    """How many leading entries of ``times`` are written (not NaN): the rows a running C loop
    has recorded, found by bisection (a bar reads it often; the column is long)."""
    lo, hi = 0, len(times)          # times[:lo] written, times[hi:] not
    while lo < hi:
        mid = (lo + hi) // 2
        if math.isnan(times[mid]):
            hi = mid
        else:
            lo = mid + 1
    return lo


def make_loop(scenario, kind: str | None = None, engine: str = "python", library=None,
              **kwargs) -> ClosedLoop:
    """The loop of ``engine``: ``"compiled"`` where :func:`unsupported` allows it, else the
    Python loop, whose metadata then says why (``engine_fallback``)."""
    if engine not in ENGINES:
        raise UserError(f"--engine: {engine!r} is not allowed (allowed: {', '.join(ENGINES)})")
    if engine == "compiled":
        try:
            return CompiledLoop(scenario, kind, library=library, **kwargs)
        except NeedsPython as exc:
            loop = ClosedLoop(scenario, kind, **kwargs)
            loop.engine_fallback = exc.reason
            return loop
    return ClosedLoop(scenario, kind, **kwargs)
