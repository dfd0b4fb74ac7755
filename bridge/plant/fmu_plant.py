"""The plant FMU as a Python object: a thin, fast wrapper over FMPy's FMU2Slave / FMU3Slave.

Value-reference arrays and ctypes buffers are resolved once at construction, and the hot path
(:meth:`FmuPlant.step`) calls the raw ``fmi2SetReal/fmi2DoStep/fmi2GetReal`` (or the FMI 3
``Float64`` equivalents) directly, without FMPy's per-call argument logging.

>>> with FmuPlant("ConstrainedRobot", params={"mu": 0.15}) as plant:   # doctest: +SKIP
...     plant.initialize()
...     y = plant.step(0.0, 1e-3, {"u1": 3.0, "u2": 0.0})
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import tempfile
import weakref
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

from fmpy import extract, read_model_description
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.fmi3 import FMU3Slave, fmi3LogMessageCallback

from fmu_src.build import ensure_fmu
from smc_hil.errors import ConfigError, SmcHilError, UserError

#: Every FmuPlant not yet closed (the test suite's leak check reads this).
OPEN_PLANTS: weakref.WeakSet[FmuPlant] = weakref.WeakSet()
#: FMU instances left after a Fatal status (never freed: see FmuPlant.close).
_ABANDONED: list = []

_STATUS = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
FATAL = 4   # fmi2Fatal = fmi3Fatal


def _status_name(status: int) -> str:
    """``"Error"`` for 3 etc.; an out-of-range status as its number."""
    return _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
_libc = ctypes.CDLL(None)
UNZIP_PREFIX = "smc_fmu_"
#: Log lines an instance keeps (a chatty FMU with logging on must not grow memory without end).
MAX_MESSAGES = 1000


def _namespace_tag() -> str:
    """Eight hex digits naming this kernel boot and PID namespace.

    The VM harness shares /tmp with the host; a PID is only meaningful inside its own
    namespace, so the orphan sweep must never judge another namespace's directories.
    """
    parts = []
    for path in ("/proc/sys/kernel/random/boot_id", "/proc/self/ns/pid"):
        try:
            parts.append(os.readlink(path) if path.endswith("/pid") else Path(path).read_text())
        except OSError:
            parts.append("?")
    return hashlib.sha1("|".join(parts).encode()).hexdigest()[:8]


def unzip_prefix(pid: int | None = None) -> str:
    """Prefix of the unzipped-FMU directories of process ``pid`` (default: this one)."""
    return f"{UNZIP_PREFIX}{_namespace_tag()}_{os.getpid() if pid is None else pid}_"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True   # exists, owned by someone else
    return True


def sweep_orphans() -> list[Path]:
    """Remove unzipped FMUs left by dead processes of this namespace; return what was removed.

    close() and the finalizer cover every exit that runs Python code; a process killed with
    SIGKILL (``hil`` kills a child that does not stop in time) cannot clean up, so the next
    FmuPlant does it.
    """
    removed = []
    tag = _namespace_tag()
    for path in Path(tempfile.gettempdir()).glob(f"{UNZIP_PREFIX}{tag}_*_*"):
        pid = path.name[len(UNZIP_PREFIX) + len(tag) + 1:].split("_", 1)[0]
        try:
            mine = path.is_dir() and path.stat().st_uid == os.getuid()
        except OSError:
            continue
        if mine and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _remove_unzip_dir(path: str) -> None:
    shutil.rmtree(path, ignore_errors=True)


def _keep_dir(path: str) -> None:
    """An unzipped FMU handed in by the caller stays (it is the caller's)."""


class _StateApi(NamedTuple):
    get: Callable
    set: Callable
    free: Callable
    serialize: Callable
    deserialize: Callable


class PlantError(SmcHilError):
    """An FMU call returned an error status; the message carries the FMU's log lines."""


class FmuPlant:
    """One instance of a plant FMU (see ``docs/interfaces.md``).

    Parameters
    ----------
    model : ``"ConstrainedRobot"`` or ``"FrictionDrive1D"``.
    fmi_version : ``"2.0"`` or ``"3.0"``.
    params : parameter name -> value in SI units (e.g. ``{"m1": 1.5}`` [kg]); set before
        initialization, checked by the FMU at exit of initialization mode.
    fmu_path : use this ``.fmu`` (or this already unzipped FMU directory, used in place) instead
        of the cached build from ``fmu_src.build.ensure_fmu``.
    names : the controller's names of the FMU's variables (controller name -> FMU variable
        name, ``None``: the FMU has none, the output reads NaN); inputs, outputs and the dicts
        of :meth:`step`/:meth:`outputs` then use the controller's names, and only the mapped
        variables. Default: the FMU's own names, all its inputs and outputs.
    logging_on : instantiate with logging on (FMUs that log nothing otherwise, even errors).
    """

    def __init__(self, model: str, fmi_version: str = "2.0", params: Mapping[str, float] = {},
                 fmu_path: str | Path | None = None, names: Mapping[str, str | None] | None = None,
                 logging_on: bool = False) -> None:
        if fmu_path is None:
            fmu_path = ensure_fmu(model, fmi_version)
        self.model, self.fmi_version = model, fmi_version
        self.messages: list[str] = []
        md = read_model_description(str(fmu_path))
        if md.fmiVersion != fmi_version:
            raise UserError(f"{fmu_path}: FMI version is {md.fmiVersion}, expected {fmi_version}")
        variables = {v.name: v for v in md.modelVariables}
        self._vr = {name: v.valueReference for name, v in variables.items()}
        self._logging_on = logging_on
        in_vars, out_vars = self._bind_names(md, names)
        self._params = dict(params)
        parameters = {v.name for v in md.modelVariables if v.causality == "parameter"}
        unknown = sorted(set(self._params) - parameters)
        if unknown:
            raise UserError(f"{model}: unknown parameter(s) {', '.join(unknown)} "
                            f"(allowed: {', '.join(sorted(parameters))})")
        self._in_vr = (ctypes.c_uint * len(in_vars))(*[self._vr[n] for n in in_vars])
        self._in_val = (ctypes.c_double * len(in_vars))()
        self._in_index = {n: i for i, n in enumerate(self.input_names)}
        self._out_vr = (ctypes.c_uint * len(out_vars))(*[self._vr[n] for n in out_vars])
        self._out_val = (ctypes.c_double * len(out_vars))()
        sweep_orphans()
        # An already unzipped FMU (a sweep worker's copy, unzipped once per process) is used
        # in place and kept; a .fmu is unzipped into a directory of this instance.
        unzipped = Path(fmu_path).is_dir()
        self._unzip = str(fmu_path) if unzipped else tempfile.mkdtemp(prefix=unzip_prefix())
        # Runs on close(), on garbage collection and at interpreter exit (atexit), whichever
        # comes first; it holds no reference to self, so an unclosed plant still gets collected.
        self._remove_unzip = weakref.finalize(self, _keep_dir if unzipped else _remove_unzip_dir,
                                              self._unzip)
        try:
            if not unzipped:
                extract(str(fmu_path), self._unzip)
            cls = FMU2Slave if fmi_version == "2.0" else FMU3Slave
            token = md.guid if fmi_version == "2.0" else md.instantiationToken
            self._fmu = cls(guid=token, unzipDirectory=self._unzip,
                            modelIdentifier=md.coSimulation.modelIdentifier, instanceName=model)
        except BaseException as exc:   # KeyboardInterrupt during extract must not leak either
            self._remove_unzip()
            if not isinstance(exc, Exception):
                raise
            raise PlantError(f"{fmu_path}: cannot load the FMU: {exc}") from exc
        self._component = None
        self._initialized = False
        self._fatal = False   # an FMI call returned Fatal: no FMI call may follow
        OPEN_PLANTS.add(self)

    def _bind_names(self, md, names: Mapping[str, str | None] | None) -> tuple[list[str], list[str]]:
        """Set input_names/output_names (and the NaN outputs); return the FMU variables of the
        inputs and of the read outputs, in that order."""
        fmu_in = [v.name for v in md.modelVariables if v.causality == "input"]
        fmu_out = [v.name for v in md.modelVariables if v.causality == "output"]
        if names is None:
            self.input_names, self._out_keys, self._absent = tuple(fmu_in), tuple(fmu_out), {}
            self.output_names = self._out_keys
            return fmu_in, fmu_out
        self.input_names = tuple(n for n, v in names.items() if v in fmu_in)
        self._out_keys = tuple(n for n, v in names.items() if v in fmu_out)
        self._absent = {n: math.nan for n, v in names.items() if v is None}
        self.output_names = self._out_keys + tuple(self._absent)
        return [names[n] for n in self.input_names], [names[n] for n in self._out_keys]

    # ---- life cycle ----------------------------------------------------------------------

    def _log(self, status: int, message: bytes) -> None:
        if len(self.messages) >= MAX_MESSAGES:
            del self.messages[: MAX_MESSAGES // 2]
        self.messages.append(f"[{_status_name(status)}] {message.decode(errors='replace')}")

    def _log2(self, env, name, status, category, message) -> None:
        self._log(status, message)   # FMI 2 logger signature

    def _log3(self, env, status, category, message) -> None:
        self._log(status, message)   # FMI 3 logMessage signature

    def initialize(self, start_time: float = 0.0) -> None:
        """Instantiate the FMU, set the parameters and initialize it at ``start_time`` [s]."""
        if self._component is not None:
            raise PlantError(f"{self.model}: initialize() called twice")
        f = self._fmu
        if self.fmi_version == "2.0":
            from fmpy.logging import addLoggerProxy
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(self._log2)
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(_libc.calloc)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(_libc.free)
            addLoggerProxy(ctypes.byref(cb))
            self._callbacks = cb
            self._guarded(lambda: f.instantiate(callbacks=cb, loggingOn=self._logging_on))
            self._component = f.component
            self._guarded(lambda: f.setupExperiment(startTime=start_time))
            self._guarded(f.enterInitializationMode)
        else:
            self._logger = fmi3LogMessageCallback(self._log3)
            self._guarded(lambda: f.instantiate(loggingOn=self._logging_on, logMessage=self._logger))
            self._component = f.component
            self._guarded(lambda: f.enterInitializationMode(startTime=start_time))
        if self._params:
            names = list(self._params)
            self._guarded(lambda: self._set([self._vr[n] for n in names], [float(self._params[n]) for n in names]))
        self._guarded(f.exitInitializationMode)
        self._bind_raw()
        self._initialized = True

    def _set(self, vrs: list[int], values: list[float]) -> None:
        if self.fmi_version == "2.0":
            self._fmu.setReal(vrs, values)
        else:
            self._fmu.setFloat64(vrs, values)

    def _bind_raw(self) -> None:
        """Resolve the raw C functions used on the hot path (no FMPy call logging)."""
        dll, c = self._fmu.dll, ctypes.c_void_p(self._component)
        self._c = c
        if self.fmi_version == "2.0":
            self._raw_set, self._raw_get = dll.fmi2SetReal, dll.fmi2GetReal
            self._raw_step = dll.fmi2DoStep
            self._raw_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
            for fn in (self._raw_set, self._raw_get):
                fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
        else:
            self._raw_set, self._raw_get = dll.fmi3SetFloat64, dll.fmi3GetFloat64
            for fn in (self._raw_set, self._raw_get):
                fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p,
                               ctypes.c_size_t]
            self._raw_step = dll.fmi3DoStep
            self._raw_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_bool,
                                       ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
            self._flags = (ctypes.c_bool * 3)()
            self._last_time = ctypes.c_double()
        for fn in (self._raw_set, self._raw_get, self._raw_step):
            fn.restype = ctypes.c_int

    def _guarded(self, call):
        try:
            return call()
        except Exception as exc:   # FMPy raises FMICallException (or plain Exception)
            self._fatal = self._fatal or getattr(exc, "status", None) == FATAL
            raise PlantError(self._describe(str(exc))) from exc

    def _describe(self, what: str) -> str:
        log = "; ".join(self.messages[-3:]) or "no log message"
        return f"{self.model} (FMI {self.fmi_version}): {what}: {log}"

    def _check(self, status: int, what: str) -> None:
        if status > 1:   # Discard, Error, Fatal
            self._fatal = self._fatal or status == FATAL
            raise PlantError(self._describe(f"{what} returned {_status_name(status)}"))

    # ---- stepping ------------------------------------------------------------------------

    def _require(self) -> None:
        if not self._initialized:
            raise PlantError(f"{self.model}: call initialize() first (or the plant is closed)")

    def step(self, t: float, h: float, inputs: Mapping[str, float]) -> dict[str, float]:
        """Set ``inputs`` [N], advance from ``t`` to ``t + h`` [s]; return the outputs at ``t + h``.

        Inputs not named keep their previous value (start value 0 N).
        """
        self.set_inputs(inputs)
        if self.fmi_version == "2.0":
            self._check(self._raw_step(self._c, t, h, 1), "fmi2DoStep")
        else:
            fl = self._flags
            self._check(self._raw_step(self._c, t, h, True, ctypes.byref(fl, 0), ctypes.byref(fl, 1),
                                       ctypes.byref(fl, 2), ctypes.byref(self._last_time)), "fmi3DoStep")
        return self.outputs()

    def set_inputs(self, inputs: Mapping[str, float]) -> None:
        """Set ``inputs`` [N] now (outputs read next reflect them: lambda feeds through u2)."""
        self._require()
        try:
            for name, value in inputs.items():
                self._in_val[self._in_index[name]] = value
        except KeyError as exc:
            raise UserError(f"{self.model}: unknown input {exc} (allowed: {', '.join(self.input_names)})") from None
        n = len(self.input_names)
        if self.fmi_version == "2.0":
            self._check(self._raw_set(self._c, self._in_vr, n, self._in_val), "fmi2SetReal")
        else:
            self._check(self._raw_set(self._c, self._in_vr, n, self._in_val, n), "fmi3SetFloat64")

    def outputs(self) -> dict[str, float]:
        """Current outputs (name -> value, SI units)."""
        self._require()
        n = len(self._out_keys)
        if self.fmi_version == "2.0":
            self._check(self._raw_get(self._c, self._out_vr, n, self._out_val), "fmi2GetReal")
        else:
            self._check(self._raw_get(self._c, self._out_vr, n, self._out_val, n), "fmi3GetFloat64")
        out = dict(zip(self._out_keys, self._out_val))
        if self._absent:
            out.update(self._absent)
        return out

    # ---- FMU state -----------------------------------------------------------------------

    def _state_api(self) -> _StateApi:
        """FMPy's FMU-state calls of this FMI version (the names differ in case only)."""
        f = self._fmu
        if self.fmi_version == "2.0":
            return _StateApi(f.getFMUstate, f.setFMUstate, f.freeFMUstate, f.serializeFMUstate,
                             f.deSerializeFMUstate)
        return _StateApi(f.getFMUState, f.setFMUState, f.freeFMUState, f.serializeFMUState,
                         f.deserializeFMUState)

    def get_state(self) -> bytes:
        """Serialized FMU state (time, integrator state, inputs, parameters) as bytes."""
        self._require()
        api = self._state_api()
        state = self._guarded(api.get)
        try:
            return bytes(self._guarded(lambda: api.serialize(state)))
        finally:
            api.free(state)

    def set_state(self, state: bytes) -> None:
        """Restore a state returned by :meth:`get_state` (same model and FMI version)."""
        self._require()
        api = self._state_api()
        s = self._guarded(lambda: api.deserialize(state))
        try:
            self._guarded(lambda: api.set(s))
        finally:
            api.free(s)
        # the inputs held in the restored state become the ones the next step() starts from
        n = len(self.input_names)
        if self.fmi_version == "2.0":
            self._check(self._raw_get(self._c, self._in_vr, n, self._in_val), "fmi2GetReal")
        else:
            self._check(self._raw_get(self._c, self._in_vr, n, self._in_val, n), "fmi3GetFloat64")

    def close(self) -> None:
        """Terminate and free the instance, unload the library, remove the unzipped files.

        After a Fatal status the FMI standard allows no further call, fmiFreeInstance included
        ("computations irreparably corrupted"): the instance and its library are then left as
        they are (pythonfmu's, freed after a Python exception in the model, corrupt the
        interpreter's reference counts and crash this process later).
        """
        if getattr(self, "_fmu", None) is None:
            return
        f, self._fmu = self._fmu, None
        self._initialized = False
        try:
            if self._fatal:
                _ABANDONED.append(f)   # keeps the library loaded for as long as the process
            elif self._component is not None:
                try:
                    f.terminate()
                except Exception:
                    pass   # terminate is refused in the Error state; freeing is still right
                f.freeInstance()
            else:
                f.freeLibrary()
        finally:
            OPEN_PLANTS.discard(self)
            self._remove_unzip()

    def __enter__(self) -> FmuPlant:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def check_parameters(model: str, fmi_version: str, params: Mapping[str, float],
                     source: str) -> None:
    """Initialize a throw-away instance with ``params``; raise ConfigError if the FMU refuses.

    The FMU is the one authority on its parameter ranges (cross-checks such as mu_s >= mu
    included), so a run validates them this way before it writes anything.
    """
    check_initializes(FmuPlant(model, fmi_version, params), source, "plant")


def check_initializes(plant: FmuPlant, source: str, key: str) -> None:
    """Initialize ``plant`` (not yet initialized) and close it; if the FMU refuses, raise
    ConfigError naming ``source``, ``key`` and the FMU's last error on one line."""
    try:
        plant.initialize(0.0)
    except PlantError:
        errors = [m for m in plant.messages if "[Error]" in m or "[Fatal]" in m] or plant.messages[-1:]
        problem = errors[-1].split("] ", 1)[-1] if errors else "initialization failed"
        problem = " ".join(problem.split())   # an FMU's message may span lines
        raise ConfigError(source, key, f"rejected by the {plant.model} FMU: {problem}") from None
    finally:
        plant.close()
