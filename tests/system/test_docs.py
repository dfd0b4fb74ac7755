"""Every shell command and Python snippet that README.md and docs/*.md show runs here (issue 22).

Tool: sybil (``sybil.parsers.markdown.lexers.FencedCodeBlockLexer``) finds the fenced blocks,
their info strings and positions -- the documentation-testing library's own CommonMark lexer
(fences in lists and quotes, nesting), so nothing here re-implements Markdown. Sybil's pytest
plugin evaluates Python and doctest regions but has no evaluator for shell commands, and
pytest-codeblocks runs a shell block as one script (no per-command shorter duration, expected exit
status or figure check; pytest-examples is for Python only), so this module runs the regions
itself, one test per command, against the one table COMMANDS below.

How a command runs -- every deviation from the text a user types is in its table entry:

- in one temporary workspace per session: ``.venv`` and ``benchmarks/`` linked to the checkout's,
  ``hil_configs/`` and the Makefile copied (a file written next to a config, e.g. the pythonfmu
  FMU, lands in the copy); the checkout's ``git status`` is the same before and after
  (``test_documented_commands_leave_the_checkout_clean``);
- ``extra``: arguments appended (a shorter ``--duration`` where the text's figure does not need
  the full run); ``spec_cut``: a sweep spec of the workspace copy cut to fewer runs;
- ``status``: the exit statuses the docs promise (realtime runs may also miss deadlines on this
  shared machine: 5 is then accepted and the entry says so);
- ``check``: a figure the docs quote, compared with a stated tolerance.

A command whose entry is SKIP needs hardware this machine lacks, other machines, or minutes of
benchmark; the reason is in the entry. A command in the docs without an entry (new, or changed
in any way) fails ``test_every_documented_command_has_an_entry``; an entry no doc holds any more
fails it too. Inline ``smc-hil ...`` spans of the prose are parsed by the CLI (options, required
flags) with their placeholders filled in (``test_inline_commands_parse``).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from sybil import Document
from sybil.parsers.markdown.lexers import FencedCodeBlockLexer

from smc_hil import REPO_ROOT
from smc_hil.cli import build_parser

#: README.md and every docs/*.md (a new doc is tested from the day it is added).
DOCS = ("README.md", *sorted(str(p.relative_to(REPO_ROOT)) for p in (REPO_ROOT / "docs").glob("*.md")))
SHELL_INFO = ("", "sh", "bash", "console", "shell")


# -- the documents' commands -------------------------------------------------------------------
@dataclass(frozen=True)
class DocCommand:
    """One shell command of a doc (continuation lines joined, the trailing comment dropped; a
    here-document's body is part of it: its key ends with the body's hash, so an edit of the
    body is a changed command)."""

    doc: str
    line: int
    text: str  # normalized: shlex tokens joined by one space (+ " #" body hash: here-documents)
    setup: tuple[str, ...]  # the variable assignments before it in its block (D=...)
    script: str = ""  # what bash runs, when it is not ``text`` (a here-document)


def _blocks(doc: str) -> list[tuple[int, str, str]]:
    """(line, info string, source) of every fenced block of ``doc``, by sybil's lexer."""
    text = (REPO_ROOT / doc).read_text()
    lexer = FencedCodeBlockLexer(r"[a-z]*", mapping={"language": "language", "source": "source"})
    return [(text.count("\n", 0, r.start) + 1, r.lexemes["language"], str(r.lexemes["source"]))
            for r in lexer(Document(text, str(REPO_ROOT / doc)))]


def _shell_commands(doc: str, line: int, source: str) -> list[DocCommand]:
    out, setup = [], []
    lines = source.replace("\\\n", " ").splitlines()
    n = 0
    while n < len(lines):
        raw, n = lines[n], n + 1
        tokens = shlex.split(raw, comments=True)
        if not tokens:
            continue
        if re.fullmatch(r"[A-Z_]+=\S+", tokens[0]) and len(tokens) == 1:
            setup.append(tokens[0])
            continue
        text, script = " ".join(tokens), ""
        here = next((t[2:].lstrip("-") for t in tokens if t.startswith("<<")), None)
        if here:  # the body up to its terminator belongs to this command
            end = lines.index(here, n)
            body = "\n".join(lines[n:end])
            text += " #" + hashlib.sha1(body.encode()).hexdigest()[:8]
            script, n = "\n".join([raw, body, here]), end + 1
        out.append(DocCommand(doc, line + n - (script.count("\n") + 1) + 1, text, tuple(setup),
                              script))
    return out


def doc_commands() -> list[DocCommand]:
    return [cmd for doc in DOCS for line, info, source in _blocks(doc) if info in SHELL_INFO
            for cmd in _shell_commands(doc, line, source)]


def python_snippets() -> list[tuple[str, int, str]]:
    return [(doc, line, source) for doc in DOCS for line, info, source in _blocks(doc)
            if info == "python"]


def toml_snippets() -> list[tuple[str, int, str]]:
    return [(doc, line, source) for doc in DOCS for line, info, source in _blocks(doc)
            if info == "toml"]


def _inline_spans(doc: str) -> list[str]:
    """Inline code spans of the prose (fenced blocks removed) that start with ``smc-hil ``."""
    text = re.sub(r"^([ \t]*)```.*?^\1```", "", (REPO_ROOT / doc).read_text(), flags=re.M | re.S)
    return [" ".join(s.split()) for s in re.findall(r"`(smc-hil [^`]+)`", text)]


# -- what each command is checked for -------------------------------------------------------------
def _metrics(ws: Path, run: str) -> dict:
    return json.loads((ws / run / "metrics.json").read_text())


def _close(value: float, quoted: float, rel: float) -> None:
    assert abs(value - quoted) <= rel * abs(quoted), f"{value:.4g} vs the quoted {quoted:.4g}"


def check_sim(ws: Path) -> None:
    # README: max |s1| after 1 s that simulate reaches at 10 kHz, 4.4e-7 m/s (2 digits: 2 %)
    _close(_metrics(ws, "runs/sim")["max_abs_s1_after_1s"], 4.4e-7, 0.02)


def check_paper_law(ws: Path) -> None:
    # README adaptive section: lambda settles 2.8 N high, 8.79 N against 6 N (+-0.05 N)
    m = _metrics(ws, "runs/paper-law")
    _close(m["final_lambda"], 8.79, 0.05 / 8.79)
    assert m["final_lambda_ref"] == 6.0


def check_lag(ws: Path) -> None:
    # README table, row tau_u = 1 ms (the example scenario's value): 1.7 um, 0.049 N, 2.0e-4 m/s
    m = _metrics(ws, "runs/lag")
    _close(m["max_abs_q1_err_last_1s"], 1.7e-6, 0.05)
    _close(m["max_abs_lambda_err_last_1s"], 0.049, 0.02)
    _close(m["max_abs_s1_after_1s"], 2.0e-4, 0.05)


def check_bus_load(out: str) -> None:
    # README bus protocol: 333-405 us of a 1 ms cycle at 1 Mbit/s (33-40 %), as check-config says
    assert "333-405 us = 33% (no stuffing) .. 40% (worst-case stuffing)" in out


def check_smoke_slopes(ws: Path) -> None:
    # README sweeps: fitted slopes 1.00 smc1, 1.99 suboptimal, 1.99 super-twisting (+-0.01)
    import pandas as pd  # deferred: pandas (the acceptance extra) only where a table is read
    df = pd.read_parquet(ws / "runs/smoke/results")
    for kind, slope in (("smc1", 1.00), ("suboptimal", 1.99), ("super-twisting", 1.99)):
        rows = df[df["controller"] == kind].sort_values("scenario.rate_hz")
        fit = np.polyfit(np.log(1.0 / rows["scenario.rate_hz"]), np.log(rows["max_abs_s1_after_1s"]), 1)
        assert abs(fit[0] - slope) <= 0.01, (kind, fit[0])


def check_lag_tau(ws: Path) -> None:
    # README table, rows tau_u = 0 and 10 ms: max |q1 - q1d|, max |lambda - lambda_d|, max |s1|
    import pandas as pd  # deferred: pandas (the acceptance extra) only where a table is read
    df = pd.read_parquet(ws / "runs/lag-tau/results").set_index("plant_fmu.parameters.tau_u")
    for tau, q1_err, lam_err, s1 in ((0.0, 0.8e-6, 0.044, 4.5e-5), (0.01, 128e-6, 0.201, 7.9e-3)):
        _close(df.loc[tau, "max_abs_q1_err_last_1s"], q1_err, 0.07)
        _close(df.loc[tau, "max_abs_lambda_err_last_1s"], lam_err, 0.02)
        _close(df.loc[tau, "max_abs_s1_after_1s"], s1, 0.02)


def check_faulty(ws: Path) -> None:
    # README bus faults: injected (seed 3) and rejected kind by kind, 2 samples missing at the end
    t = _metrics(ws, "runs/faulty")["timing"]
    injected = {k: v for k, v in t["faults"].items() if v}
    assert injected == {"plant.duplicate": 55, "controller.duplicate": 47, "plant.corrupt": 2,
                        "controller.corrupt": 1, "plant.babble": 111, "controller.babble": 84}
    rejected = t["frames_rejected"]
    assert (rejected["controller.repeated"], rejected["plant.repeated"]) == (55, 47)
    assert (rejected["controller.corrupted"], rejected["plant.corrupted"]) == (2, 1)
    assert (rejected["controller.unknown"], rejected["plant.unknown"]) == (111, 84)
    assert "2 of 501 samples missing" in " ".join(_metrics(ws, "runs/faulty")["outcome"]["reasons"])


def check_monitor_url(out: str) -> None:
    assert re.search(r"live monitor at http://127\.0\.0\.1:\d+/", out), out


def check_validate(out: str) -> None:
    assert "0 problems found" in out.lower() or "no problems found" in out.lower(), out


# -- the table ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Run:
    extra: tuple[str, ...] = ()  # arguments appended to the documented command
    status: frozenset = frozenset({0})
    check: Callable[[Path], None] | None = None  # figures, read from the workspace
    check_out: Callable[[str], None] | None = None  # figures, read from stdout + stderr
    needs: tuple[str, ...] = ()  # commands (table keys) whose output this one reads
    spec_cut: dict = field(default_factory=dict)  # workspace sweep spec: {(table, key): value}
    why: str = ""  # why the deviation from the documented command


@dataclass(frozen=True)
class Skip:
    reason: str


REALTIME = frozenset({0, 5})  # 5: deadlines missed -- this 2-core machine is shared and loaded
SHORT = ("--duration", "2")
SHORT_WHY = "2 s instead of 5 s: the goals' last 0.5 s window is met by then"
DEMO = "make demo"
BUILD = "smc-hil build-fmu --out build/fmus"
XC = "smc-hil export-fmus --out runs/xc"
SSP = "smc-hil export-ssp --scenario cartesian --rate 1000 --out cartesian.ssp"
CONTAINER = "smc-hil export-container --scenario cartesian --rate 1000 --out cartesian.fmu"
PYFMU = ("pythonfmu build -f hil_configs/examples/plants/compliant_robot.py "
         "-d hil_configs/examples/plants")

COMMANDS: dict[str, Run | Skip] = {
    # README quick start
    DEMO: Run(extra=("DEMO_ARGS=--duration 2", "-o", ".venv/.installed"), why=SHORT_WHY + "; -o: "
              "the linked .venv counts as installed (make would rebuild it after a pyproject edit)"),
    "make test": Skip("the whole test suite, this module included (the lead's run)"),
    # README command line
    "smc-hil simulate --scenario cartesian --out runs/sim": Run(check=check_sim),
    "smc-hil simulate --scenario cartesian-adaptive --out runs/adaptive": Run(),
    "smc-hil simulate --scenario friction-1dof --controller pid --out runs/pid": Run(
        status=frozenset({6})),
    "smc-hil simulate --scenario cartesian --set suboptimal.V_M1=80 --rate 2000 --out runs/x": Run(),
    "smc-hil hil --config hil_configs/vcan.toml --out runs/vcan": Skip(
        "needs SocketCAN vcan0 (this kernel has none; tests/system/test_vcan_in_vm.py runs hil over "
        "vcan0 in a VM)"),
    "smc-hil hil --config hil_configs/realtime.toml --out runs/rt": Run(
        extra=SHORT, status=REALTIME, why=SHORT_WHY),
    "smc-hil hil --config hil_configs/cia402-sim.toml --out runs/c402": Run(
        extra=("--duration", "1"), status=frozenset({0, 6}),
        why="1 s: the CiA 402 path is the subject, not convergence (6 accepted)"),
    # README acceptance tests (issue 18; tests/system/test_acceptance_plugin.py tests the plugin itself)
    "smc-hil test -k one_dof --junit runs/acceptance.xml --html runs/acceptance.html": Run(),
    "smc-hil test -m not realtime --junit runs/acceptance.xml": Skip(
        "the whole suite: 8 HIL runs, about 4 minutes on this machine; its parts run in "
        "tests/system/test_acceptance_plugin.py (smc-hil test -k one_dof, the plugin on simulate and "
        "hil jobs)"),
    "smc-hil test --hil-bus socketcan:vcan0": Skip(
        "needs SocketCAN vcan0 (this kernel has none); an absent bus skips with the reason: "
        "tests/system/test_acceptance_plugin.py::test_absent_bus_skips_with_the_reason"),
    "smc-hil test --hil-config rig.toml --hil-bus socketcan:can0 --hil-out runs/rig": Skip(
        "needs a rig on can0 and its config"),
    "smc-hil test -n 2 -m not realtime": Skip(
        "the whole suite on two workers (minutes); tests/system/test_acceptance_plugin.py runs one "
        "HIL job on two xdist workers at once"),
    # README adaptive section
    "smc-hil simulate --scenario cartesian-adaptive --set adaptation.gamma_g=0 --out runs/paper-law":
        Run(status=frozenset({6}), check=check_paper_law),
    # README results
    "smc-hil export runs/demo --format mf4": Run(needs=(DEMO,)),
    "smc-hil export runs/demo --format parquet": Run(needs=(DEMO,)),
    "smc-hil report runs/demo": Run(needs=(DEMO,)),
    # README live monitor
    "smc-hil hil --config hil_configs/realtime.toml --monitor --out runs/rt": Run(
        extra=SHORT, status=REALTIME, check_out=check_monitor_url, why=SHORT_WHY),
    "smc-hil monitor --config runs/rt/run.toml": Skip(
        "joins a running hil's bus: tests/system/test_monitor.py joins a monitor to a running hil"),
    "smc-hil monitor --config hil_configs/vcan.toml --port 8080": Skip("needs SocketCAN vcan0"),
    # README bus faults
    ("smc-hil hil --duration 1 --set faults.seed=3 --set faults.sides=both --set "
     "faults.duplicate_rate=0.05 --set faults.corrupt_rate=0.002 --set faults.babble_rate=0.1 "
     "--set timing.lockstep_timeout_s=0.2 --out runs/faulty"): Run(status=frozenset({6}),
                                                                 check=check_faulty),
    ".venv/bin/python benchmarks/bench_realtime_accuracy.py --duration 3 --out runs/accuracy": Skip(
        "a 5-minute benchmark (9 realtime HIL runs and their predictions); `make bench` runs it"),
    "smc-hil simulate --scenario cartesian --rate 1000 --actuation-phase 0.7 --out runs/phase": Run(),
    ".venv/bin/python benchmarks/bench_fault_campaign.py --figure runs/fault_campaign.png": Skip(
        "a 2.5-minute benchmark (72 runs); `make bench` runs it"),
    (".venv/bin/python benchmarks/bench_vm_realtime.py --rate 100 --duration 5 --repeats 1 "
     "--lockstep-s 0.2 --cia402 vcan"): Skip(
        "boots the QEMU VM for tens of minutes (a benchmark); test_vcan_in_vm.py boots it for the suite"),
    # README using the FMUs (and docs/using-fmus.md)
    BUILD: Run(),
    XC: Run(),
    ".venv/bin/fmpy info build/fmus/ConstrainedRobot_fmi2.fmu": Run(needs=(BUILD,)),
    ".venv/bin/fmpy validate build/fmus/ConstrainedRobot_fmi3.fmu": Run(needs=(BUILD,)),
    (".venv/bin/fmpy simulate $D/ConstrainedRobot.fmu --input-file $D/ConstrainedRobot_in.csv "
     "--output-interval 1e-3 --stop-time 2 --start-values mu 0.1 --output-file runs/out.csv"):
        Run(needs=(XC,)),
    ".venv/bin/python -m fmpy.cross_check.validate_vendor_repo runs/xc": Run(
        needs=(XC,), check_out=check_validate),
    # README bring your own plant FMU
    ".venv/bin/" + PYFMU: Run(),
    "smc-hil simulate --scenario hil_configs/examples/plants/cartesian-lag.toml --out runs/lag": Run(
        needs=(".venv/bin/" + PYFMU,), check=check_lag),
    "smc-hil hil --set run.scenario=hil_configs/examples/plants/cartesian-lag.toml --out runs/lag-hil":
        Run(needs=(".venv/bin/" + PYFMU,), extra=SHORT, status=frozenset({0, 6}),
            why="2 s: the pythonfmu plant behind the bus is the subject (6 accepted)"),
    "smc-hil sweep --spec hil_configs/sweeps/lag-tau.toml --out runs/lag-tau": Run(
        needs=(".venv/bin/" + PYFMU,), extra=("--no-progress",), check=check_lag_tau,
        spec_cut={("axes.plant_fmu.parameters.tau_u", "values"): [0.0, 0.01]},
        why="the table's first and last rows only (2 of 6 runs)"),
    # README sweeps
    # README the closed loop in other tools (they write into the working directory: here the
    # workspace; cartesian.ssp is not ignored by the checkout's .gitignore)
    SSP: Run(),
    "smc-hil check-config cartesian.ssp": Run(needs=(SSP,)),
    ".venv/bin/python - <<PY #67c9e412": Run(needs=(SSP,)),
    CONTAINER: Run(),
    (".venv/bin/fmpy simulate cartesian.fmu --output-interval 1e-3 --output-variables plant.q1 "
     "controller.lambda controller.u1 controller.u2"): Run(needs=(CONTAINER,)),
    "smc-hil simulate --scenario cartesian --rate 1000 --coupling parallel --out runs/parallel":
        Run(),
    # README sweeps
    "smc-hil sweep --spec hil_configs/sweeps/smoke.toml --out runs/smoke": Run(
        extra=("--no-progress",), check=check_smoke_slopes),
    "smc-hil sweep --spec hil_configs/sweeps/vm1-tau.toml --out runs/vm1 --workers 2": Run(
        extra=("--no-progress",),
        spec_cut={("axes.suboptimal.V_M1", "linspace"): [10.0, 50.0, 2],
                  ("axes.scenario.rate_hz", "values"): [1000.0, 2000.0],
                  ("fixed.scenario", "duration_s"): 1.5},
        why="2 x 2 runs of 1.5 s instead of 12 x 5 of 3 s: the commands, not the map"),
    "smc-hil sweep --spec hil_configs/sweeps/masses-mu.toml --out runs/mc --resume": Run(
        extra=("--no-progress",), spec_cut={("sweep", "draws"): 2},
        why="2 draws instead of 200 (4 runs); --resume on a new folder starts it"),
    ("smc-hil sweep-plot runs/vm1 --x suboptimal.V_M1 --y scenario.rate_hz "
     "--metric reaching_time_s"): Run(
        needs=("smc-hil sweep --spec hil_configs/sweeps/vm1-tau.toml --out runs/vm1 --workers 2",)),
    "smc-hil sweep-plot runs/mc --x plant.mu --y plant.m1 --by surfaces.adaptive --metric converged":
        Run(needs=("smc-hil sweep --spec hil_configs/sweeps/masses-mu.toml --out runs/mc --resume",)),
    "smc-hil sweep-plot runs/smoke --x scenario.rate_hz --metric max_abs_s1_after_1s": Run(
        needs=("smc-hil sweep --spec hil_configs/sweeps/smoke.toml --out runs/smoke",)),
    "dask scheduler --host 10.0.0.5 --port 8786": Skip(
        "a cluster of other machines at 10.0.0.5 (tests send traffic to loopback only; "
        "tests/system/test_sweep.py runs --scheduler against a loopback scheduler)"),
    "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False dask worker tcp://10.0.0.5:8786 --nworkers 8 "
    "--nthreads 1": Skip("a worker of the 10.0.0.5 cluster (see above)"),
    ("smc-hil sweep --spec hil_configs/sweeps/masses-mu.toml --out runs/mc --scheduler "
     "tcp://10.0.0.5:8786"): Skip("the 10.0.0.5 cluster (see above)"),
    # docs/deploying.md
    "sudo ip link set can0 type can bitrate 1000000": Skip("needs a CAN adapter (can0)"),
    "sudo ip link set up can0": Skip("needs a CAN adapter (can0)"),
    "ip -details link show can0": Skip("needs a CAN adapter (can0)"),
    "smc-hil controller --config my.toml --set cia402.dry_run=true --out runs/dry": Skip(
        "my.toml is the user's config of real drives on can0"),
}

#: Inline spans: placeholder -> what stands in for it when the CLI parses the span.
PLACEHOLDERS = {"FILE": "hil_configs/default.toml", "DIR": "runs/x", "my.toml": "my.toml",
                "S": "cartesian", "R": "1000"}
#: Inline spans that are no command line (a name in prose) or a template of many.
INLINE_NOT_COMMANDS = {"smc-hil <subcommand> --help": "a template: every subcommand's --help"}


# -- the workspace and the runner ------------------------------------------------------------
@pytest.fixture(scope="session")
def workspace(tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("docs-ws")
    (ws / ".venv").symlink_to(REPO_ROOT / ".venv")
    (ws / "benchmarks").symlink_to(REPO_ROOT / "benchmarks")
    shutil.copytree(REPO_ROOT / "hil_configs", ws / "hil_configs",
                    ignore=shutil.ignore_patterns("*.fmu", "__pycache__"))
    shutil.copy(REPO_ROOT / "Makefile", ws / "Makefile")
    (ws / "runs").mkdir()
    return ws


_done: dict[str, subprocess.CompletedProcess] = {}
BY_TEXT = {c.text: c for c in doc_commands()}


def _cut_spec(ws: Path, command: str, cuts: dict) -> None:
    """Rewrite the workspace copy of the command's --spec with ``cuts`` (tomli_w or by hand)."""
    spec = ws / command.split("--spec ")[1].split()[0]
    data = tomllib.loads(spec.read_text())
    for (table, key), value in cuts.items():
        node = data
        for part in _table_path(table):
            node = node[part]
        node[key] = value
    spec.write_text(_dump_toml(data))


def _table_path(table: str) -> list[str]:
    head, _, rest = table.partition(".")
    return [head, rest] if head == "axes" and rest else table.split(".")


def _dump_toml(data: dict, prefix: str = "") -> str:
    return tomli_w.dumps(data)


def run_command(ws: Path, text: str) -> subprocess.CompletedProcess:
    """Run a documented command once per session (with its entry's deviations)."""
    if text in _done:
        return _done[text]
    entry = COMMANDS[text]
    assert isinstance(entry, Run)
    for need in entry.needs:
        prior = run_command(ws, need)
        assert prior.returncode in COMMANDS[need].status, f"{need}: {prior.stderr[-2000:]}"
    if entry.spec_cut:
        _cut_spec(ws, text, entry.spec_cut)
    cmd = BY_TEXT[text]
    extra = "".join(" " + shlex.quote(a) for a in entry.extra)
    script = "\n".join([*cmd.setup, cmd.script or text + extra])
    env = {**os.environ, "PATH": f"{ws / '.venv/bin'}{os.pathsep}{os.environ['PATH']}"}
    t0 = time.monotonic()
    proc = subprocess.run(["bash", "-c", script], cwd=ws, env=env, capture_output=True, text=True,
                          timeout=600)
    proc.wall_s = time.monotonic() - t0  # shown in a failure's message
    _done[text] = proc
    return proc


# -- the tests ---------------------------------------------------------------------------------
def test_every_documented_command_has_an_entry():
    documented = {c.text: f"{c.doc}:{c.line}" for c in doc_commands()}
    missing = {t: where for t, where in documented.items() if t not in COMMANDS}
    stale = [t for t in COMMANDS if t not in documented]
    assert not missing, f"documented commands without an entry in COMMANDS: {missing}"
    assert not stale, f"entries no doc shows any more: {stale}"


def test_docs_use_fenced_code_blocks_only():
    """An indented code block would escape the lexer (and this module)."""
    for doc in DOCS:
        text = (REPO_ROOT / doc).read_text()
        outside = re.sub(r"^([ \t]*)```.*?^\1```", "", text, flags=re.M | re.S)
        indented = re.findall(r"(?:^[ \t]*\n|^#+ .*\n)((?: {4}\S.*\n)+)", outside, re.M)
        assert not indented, f"{doc}: indented code block {indented[0]!r}"


@pytest.mark.slow
@pytest.mark.parametrize("command", [c for c in doc_commands()],
                         ids=[f"{c.doc}:{c.line}" for c in doc_commands()])
def test_documented_command(command: DocCommand, workspace: Path):
    entry = COMMANDS.get(command.text)
    if entry is None:
        pytest.fail(f"{command.doc}:{command.line}: no entry in COMMANDS for {command.text!r}")
    if isinstance(entry, Skip):
        pytest.skip(entry.reason)
    proc = run_command(workspace, command.text)
    out = proc.stdout + proc.stderr
    assert proc.returncode in entry.status, (
        f"{command.doc}:{command.line}: exit {proc.returncode} after {proc.wall_s:.0f} s\n{out[-3000:]}")
    assert "Traceback" not in out, out[-3000:]
    if entry.check is not None:
        entry.check(workspace)
    if entry.check_out is not None:
        entry.check_out(out)


@pytest.mark.parametrize("doc, line, source", python_snippets(),
                         ids=[f"{d}:{n}" for d, n, _ in python_snippets()])
def test_python_snippet(doc: str, line: int, source: str, workspace: Path, capsys):
    """Each Python block runs as written, in the workspace, after the FMUs are built."""
    proc = run_command(workspace, BUILD)
    assert proc.returncode == 0, proc.stderr
    if "libcosimpy" in source:
        pytest.importorskip("libcosimpy")
    cwd = os.getcwd()
    os.chdir(workspace)
    try:
        exec(compile(source, f"{doc}:{line}", "exec"), {"__name__": "__doc_snippet__"})
    finally:
        os.chdir(cwd)
    printed = capsys.readouterr().out
    if "read_model_description" in source:  # the text: every variable with unit, start, range
        assert re.search(r"h_internal\s+parameter s\s+start=1e-05 min=1e-09 max=1\.0", printed), printed


def test_check_config_bus_load_is_the_readmes():
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "check-config",
                           "hil_configs/default.toml"], cwd=REPO_ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    check_bus_load(proc.stdout)
    assert "333-405 us of a 1 ms cycle at 1 Mbit/s (33-40 %)" in (REPO_ROOT / "README.md").read_text()


def _inline():
    return [(doc, span) for doc in DOCS for span in _inline_spans(doc)]


@pytest.mark.parametrize("doc, span", _inline(), ids=[f"{d}:{s}" for d, s in _inline()])
def test_inline_commands_parse(doc: str, span: str):
    """Prose commands (`smc-hil ...`) are accepted by the CLI as written: options exist, every
    required flag is there (placeholders filled in from PLACEHOLDERS; ``[--x]`` is optional)."""
    if span in INLINE_NOT_COMMANDS:
        pytest.skip(INLINE_NOT_COMMANDS[span])
    argv = [PLACEHOLDERS.get(t, t) for t in shlex.split(span.replace("[", "").replace("]", ""))[1:]]
    if len(argv) < 2 and argv[-1:] != ["--help"]:
        pytest.skip("a subcommand named in prose, no command line")
    if argv[-1:] == ["--help"]:
        return  # --help exits 0 by argparse's design: parsing it would end the test process
    build_parser(argv[0]).parse_args(argv)


def test_documented_commands_leave_the_checkout_clean(workspace):
    """After the commands above (defined first, so run first): no file of the checkout was
    written or created by them -- no out.csv or xc/ in the root, no rewritten docs/img/*.png, no
    FMU built next to a config of the checkout. Source files (*.py, *.md, ...) are left out of
    the comparison: on a shared machine other people edit them meanwhile; no command writes one.
    Run alone, it first runs the commands that write the most (:data:`WRITERS`)."""
    for text in () if _done else WRITERS:
        proc = run_command(workspace, text)
        assert proc.returncode in COMMANDS[text].status, f"{text}: {proc.stderr[-2000:]}"
    after = _checkout_files()
    written = sorted(p for p, mtime in after.items() if CHECKOUT_BEFORE.get(p) != mtime)
    assert not written, f"documented commands wrote into the checkout: {written}"


#: Commands that write files (a run folder, FMUs next to a config, a build folder): what the
#: clean-checkout test runs when it runs alone.
WRITERS = (DEMO, BUILD, XC, ".venv/bin/" + PYFMU, SSP)


SOURCE_SUFFIXES = (".py", ".md", ".toml", ".c", ".h", ".xml", ".html", ".dbc", ".eds", ".txt",
                   ".cfg", ".json", ".yml", ".yaml", ".sh")
SKIP_DIRS = {".git", ".venv", "build", "__pycache__", ".pytest_cache", ".hypothesis",
             ".benchmarks", "smc_hil.egg-info", ".mutmut-cache", "runs"}  # runs/: ignored, the docs' own


def _checkout_files() -> dict[str, float]:
    """mtime of every file of the checkout but sources, caches, .venv and build/."""
    found = {}
    for root, dirs, files in os.walk(REPO_ROOT):
        dirs[:] = [d for d in dirs if d not in SKIP_DIRS]
        for name in files:
            if name != "Makefile" and not name.endswith(SOURCE_SUFFIXES):
                path = os.path.join(root, name)
                found[os.path.relpath(path, REPO_ROOT)] = os.stat(path).st_mtime_ns
    return found


CHECKOUT_BEFORE = _checkout_files()  # at collection, before any command of this module ran
