"""Thread-CPU brackets around the parts of a realtime cycle, in the child processes of one
``hil`` run: the machinery of profile_dbc_cycle.py and profile_cia402_cycle.py (a measurement
tool, not a test).

Each child of the run imports a ``sitecustomize`` first (on ``PYTHONPATH`` before the tree). In
a process whose role (``smc-hil ROLE ...``: controller, plant, cia402-sim) has brackets, every
listed function or method -- (module, class or "" for a module function, name) -> label -- is
wrapped: calls and inclusive thread CPU (``time.thread_time_ns``) add up under its label. At
exit the process writes OUT/ROLE.json: the brackets, those it could not find (a tree without
them) and the cost of one bracket call (a wrapped no-op, measured in the process: subtract it
once per nested bracket call). With ``cprofile`` = ROLE that process runs under cProfile instead
(OUT/cprofile.txt, functions by their own time; it slows the cycle several-fold, so only the
proportions mean anything).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
from collections.abc import Callable
from pathlib import Path

#: (module, class or "", name) -> label, per role.
Brackets = dict[str, dict[tuple[str, str, str], str]]

#: The sitecustomize each child runs first: brackets (or cProfile) by the role in its argv.
SITECUSTOMIZE = textwrap.dedent('''
    import atexit, importlib, json, os, sys, time
    _out = os.environ.get("CYCLE_BRACKETS_OUT")
    _specs = json.loads(os.environ.get("CYCLE_BRACKETS_SPEC", "{}"))
    _role = next((r for r in _specs if r in sys.argv[1:3]), None)
    if _out and _role:
        _acc = {}
        _clock = time.thread_time_ns

        def _wrap(label, fn):
            slot = _acc.setdefault(label, [0, 0])
            def wrapped(*a, **k):
                t0 = _clock()
                try:
                    return fn(*a, **k)
                finally:
                    slot[0] += 1
                    slot[1] += _clock() - t0
            return wrapped

        def _cost():
            w = _wrap("_cost", lambda: None)
            n, t0 = 2000, _clock()
            for _ in range(n):
                w()
            cost = (_clock() - t0) / n
            _acc.pop("_cost")
            return cost

        _missing = []
        def _install():
            for (mod, cls, name), label in _specs[_role]:
                try:
                    owner = importlib.import_module(mod)
                    owner = getattr(owner, cls) if cls else owner
                    setattr(owner, name, _wrap(label, getattr(owner, name)))
                except (ImportError, AttributeError):
                    _missing.append(".".join(k for k in (mod, cls, name) if k))

        def _dump():
            with open(os.path.join(_out, _role + ".json"), "w") as f:
                json.dump({"brackets": _acc, "missing": _missing, "bracket_cost_ns": _cost()}, f)

        if os.environ.get("CYCLE_BRACKETS_CPROFILE") == _role:
            import cProfile, pstats
            _prof = cProfile.Profile()
            _prof.enable()
            def _dump():  # noqa: F811
                _prof.disable()
                with open(os.path.join(_out, "cprofile.txt"), "w") as f:
                    pstats.Stats(_prof, stream=f).sort_stats("tottime").print_stats(60)
        else:
            _install()
        atexit.register(_dump)
''')


def run_hil(tree: Path, config: Path, brackets: Brackets, out: Path, duration_s: float,
            hil_args: list[str], cprofile: str | None = None) -> subprocess.CompletedProcess:
    """One ``smc-hil hil --config CONFIG`` run of ``duration_s`` [s] on source tree ``tree``,
    its children bracketed (or one of them profiled); the run's folder is OUT/run."""
    site = out / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    spec = {role: list(table.items()) for role, table in brackets.items()}
    env = {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{tree}", "CYCLE_BRACKETS_OUT": str(out),
           "CYCLE_BRACKETS_SPEC": json.dumps(spec),
           **({"CYCLE_BRACKETS_CPROFILE": cprofile} if cprofile else {})}
    return subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(config),
                           "--duration", str(duration_s), "--out", str(out / "run"), *hil_args],
                          capture_output=True, text=True, env=env, cwd=tree)


def print_brackets(out: Path, roles: tuple[str, ...], cycles: int) -> None:
    """Each role's brackets from OUT/ROLE.json: calls, CPU per call and per control cycle [us]."""
    for role in roles:
        path = out / f"{role}.json"
        if not path.is_file():
            continue
        data = json.loads(path.read_text())
        print(f"-- {role}: bracket cost {data['bracket_cost_ns'] / 1e3:.2f} us "
              f"(missing: {', '.join(data['missing']) or 'none'})")
        for label, (calls, ns) in data["brackets"].items():
            if calls:
                print(f"{label:36s} calls {calls:7d}  {ns / calls / 1e3:8.2f} us/call  "
                      f"{ns / cycles / 1e3:8.2f} us/cycle")


def load_average() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def run_and_report(run: Callable[[Path], int], report: Callable[[Path], None]) -> int:
    """``run(OUT)`` in a temporary folder, then cProfile's table or ``report(OUT)`` (the
    brackets), between the load average before and after."""
    print(load_average())
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        print(f"hil exit {run(out)}")
        if (out / "cprofile.txt").is_file():
            print((out / "cprofile.txt").read_text())
        elif (out / "run" / "metrics.json").is_file():
            report(out)
    print(load_average())
    return 0
