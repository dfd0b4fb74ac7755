"""Run one FMI call sequence against an unzipped plant FMU, in its own process.

Used by ``tests/contract/test_fmu_robustness.py``: a crash or a hang of the FMU then costs this process
only, and the test sees it as a return code or a timeout.  Only ctypes and json are imported so
that a case starts in a few tens of milliseconds.

stdin: JSON ``{"binary": path, "version": "2.0"|"3.0", "token": str, "n_vr": int,
"calls": [[name, *args], ...]}``; stdout: JSON ``{"results": [[status, payload], ...],
"log": [[status, message], ...]}``, one result per call (status -1: not attempted, e.g.
``restore`` without a saved state).  Calls:

``setup t0`` (FMI 2 setupExperiment; FMI 3 remembers t0 for enter), ``enter``, ``exit``,
``set vr value``, ``get`` (payload: every variable by value reference), ``step h`` from the
FMU's time as tracked here / ``step_at tc h`` (payload: lastSuccessfulTime and the variables
after the step, and before it, each None where get did not return OK), ``terminate``, ``reset``,
``save`` (get FMU state), ``restore``
(set it), ``edit_state index value`` (serialize the saved state, replace the double at index,
deserialize it: payload the deserialize status; on OK the saved state becomes the edited one).
"""

from __future__ import annotations

import ctypes as C
import json
import sys

LAST_SUCCESSFUL_TIME = 2   # fmi2StatusKind fmi2LastSuccessfulTime


class Caller:
    def __init__(self, binary: str, version: str, token: str, n_vr: int) -> None:
        self.lib = C.CDLL(binary)
        self.v3 = version == "3.0"
        self.n_vr = n_vr
        self.log: list[list] = []
        self.t = 0.0              # the FMU time as the calls so far have moved it
        self.t0 = 0.0
        self.state = C.c_void_p()
        if self.v3:
            self._cb = C.CFUNCTYPE(None, C.c_void_p, C.c_int, C.c_char_p, C.c_char_p)(self._log3)
            f = self.lib.fmi3InstantiateCoSimulation
            f.restype = C.c_void_p
            f.argtypes = [C.c_char_p, C.c_char_p, C.c_char_p, C.c_bool, C.c_bool, C.c_bool, C.c_bool,
                          C.c_void_p, C.c_size_t, C.c_void_p, C.c_void_p, C.c_void_p]
            self.c = f(b"child", token.encode(), b"", False, True, False, False, None, 0, None,
                       C.cast(self._cb, C.c_void_p), None)
        else:
            self._cb = C.CFUNCTYPE(None, C.c_void_p, C.c_char_p, C.c_int, C.c_char_p, C.c_char_p)(self._log2)
            self._callbacks = (C.c_void_p * 5)(C.cast(self._cb, C.c_void_p), None, None, None, None)
            f = self.lib.fmi2Instantiate
            f.restype = C.c_void_p
            f.argtypes = [C.c_char_p, C.c_int, C.c_char_p, C.c_char_p, C.c_void_p, C.c_int, C.c_int]
            self.c = f(b"child", 1, token.encode(), b"", C.byref(self._callbacks), 0, 1)
        assert self.c, "instantiate failed"
        self.c = C.c_void_p(self.c)

    def _log2(self, env, name, status, category, message) -> None:
        self.log.append([status, message.decode(errors="replace")])

    def _log3(self, env, status, category, message) -> None:
        self.log.append([status, message.decode(errors="replace")])

    def fn(self, name2: str, name3: str):
        return getattr(self.lib, name3 if self.v3 else name2)

    # ---- the calls ----------------------------------------------------------------------

    def setup(self, t0: float) -> tuple[int, None]:
        self.t0 = t0
        if self.v3:
            return 0, None
        st = self.lib.fmi2SetupExperiment(self.c, 0, C.c_double(0.0), C.c_double(t0), 0, C.c_double(0.0))
        if st == 0:
            self.t = t0
        return st, None

    def enter(self) -> tuple[int, None]:
        if self.v3:
            st = self.lib.fmi3EnterInitializationMode(self.c, False, C.c_double(0.0), C.c_double(self.t0),
                                                      False, C.c_double(0.0))
            if st == 0:
                self.t = self.t0
            return st, None
        return self.lib.fmi2EnterInitializationMode(self.c), None

    def exit(self) -> tuple[int, None]:
        return self.fn("fmi2ExitInitializationMode", "fmi3ExitInitializationMode")(self.c), None

    def set(self, vr: int, value: float) -> tuple[int, None]:
        vrs, vals = (C.c_uint * 1)(vr), (C.c_double * 1)(value)
        if self.v3:
            return self.lib.fmi3SetFloat64(self.c, vrs, C.c_size_t(1), vals, C.c_size_t(1)), None
        return self.lib.fmi2SetReal(self.c, vrs, C.c_size_t(1), vals), None

    def get(self) -> tuple[int, list[float]]:
        n = self.n_vr
        vrs, vals = (C.c_uint * n)(*range(n)), (C.c_double * n)()
        if self.v3:
            st = self.lib.fmi3GetFloat64(self.c, vrs, C.c_size_t(n), vals, C.c_size_t(n))
        else:
            st = self.lib.fmi2GetReal(self.c, vrs, C.c_size_t(n), vals)
        return st, list(vals)

    def step(self, h: float) -> tuple[int, dict]:
        return self.step_at(self.t, h)

    def values(self) -> list[float] | None:
        """Every variable, or None when get does not return OK."""
        status, values = self.get()
        return values if status == 0 else None

    def step_at(self, tc: float, h: float) -> tuple[int, dict]:
        before = self.values()
        last = C.c_double(float("nan"))
        if self.v3:
            flags = (C.c_bool * 3)()
            st = self.lib.fmi3DoStep(self.c, C.c_double(tc), C.c_double(h), C.c_bool(True), C.byref(flags, 0),
                                     C.byref(flags, 1), C.byref(flags, 2), C.byref(last))
        else:
            st = self.lib.fmi2DoStep(self.c, C.c_double(tc), C.c_double(h), 1)
            self.lib.fmi2GetRealStatus(self.c, LAST_SUCCESSFUL_TIME, C.byref(last))
        if st == 0:
            self.t = tc + h
        return st, {"last": last.value, "before": before, "after": self.values()}

    def terminate(self) -> tuple[int, None]:
        return self.fn("fmi2Terminate", "fmi3Terminate")(self.c), None

    def reset(self) -> tuple[int, None]:
        st = self.fn("fmi2Reset", "fmi3Reset")(self.c)
        self.t = self.t0 = 0.0
        return st, None

    def save(self) -> tuple[int, None]:
        return self.fn("fmi2GetFMUstate", "fmi3GetFMUState")(self.c, C.byref(self.state)), None

    def restore(self) -> tuple[int, None]:
        if not self.state.value:
            return -1, None
        return self.fn("fmi2SetFMUstate", "fmi3SetFMUState")(self.c, self.state), None

    def edit_state(self, index: int, value: float) -> tuple[int, None]:
        if not self.state.value:
            return -1, None
        size = C.c_size_t()
        st = self.fn("fmi2SerializedFMUstateSize", "fmi3SerializedFMUStateSize")(self.c, self.state, C.byref(size))
        if st != 0:
            return st, None
        raw = (C.c_char * size.value)()
        st = self.fn("fmi2SerializeFMUstate", "fmi3SerializeFMUState")(self.c, self.state, raw, size)
        if st != 0:
            return st, None
        doubles = C.cast(raw, C.POINTER(C.c_double))
        if 0 <= index < size.value // 8:
            doubles[index] = value
        edited = C.c_void_p()
        st = self.fn("fmi2DeSerializeFMUstate", "fmi3DeserializeFMUState")(self.c, raw, size, C.byref(edited))
        if st == 0:
            self.fn("fmi2FreeFMUstate", "fmi3FreeFMUState")(self.c, C.byref(self.state))
            self.state = edited
        return st, None

    def free(self) -> None:
        if self.state.value:
            self.fn("fmi2FreeFMUstate", "fmi3FreeFMUState")(self.c, C.byref(self.state))
        self.fn("fmi2FreeInstance", "fmi3FreeInstance")(self.c)


def main() -> None:
    job = json.load(sys.stdin)
    caller = Caller(job["binary"], job["version"], job["token"], job["n_vr"])
    results = []
    for name, *args in job["calls"]:
        results.append(list(getattr(caller, name)(*args)))
    caller.free()
    json.dump({"results": results, "log": caller.log}, sys.stdout)


if __name__ == "__main__":
    main()
