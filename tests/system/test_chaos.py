"""Chaos (issue 13): SIGKILL the plant, the controller, the embedded bus (hub) or a simulated
CiA 402 drive of a running ``smc-hil hil`` at a random cycle, many times, seeded.

For every kill: the surviving side reaches its safe state within its watchdog cycles (measured
from the logs, in cycles), the CAN trace and every CSV row written so far stay readable, ``hil``
exits non-zero naming the dead process in one line, and no child process or unzipped FMU folder
is left behind.

The runs are lockstep with small watchdogs (``--set``), so a kill's effect is counted in cycles,
not timed; they run three at a time in one module fixture (each takes ~20 s of process start-up
and result collection on the shared machine), one test per kill reads its outcome.
"""

from __future__ import annotations

import csv
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import can
import pytest

from bridge.can import codec as cc
from bridge.can.e2e import COUNTER_MOD
from bridge.hil.run import TraceMonitor
from bridge.plant.fmu_plant import unzip_prefix
from smc_hil import CONFIG_DIR, REPO_ROOT, exit_codes

#: timing-sensitive (wall-clock waits, kills mid-run): `make test` runs it after the parallel
#: phase, alone (pyproject.toml markers)
pytestmark = pytest.mark.serial

SEED = 13
#: Lockstep wait per cycle [s] and watchdog cycles of every chaos run (3 runs at a time on
#: the shared machine stall for a few 100 ms now and then: shorter ones trip before the kill).
TIMEOUT_S, WATCHDOG_CYCLES = 0.2, 3
#: CiA 402: the drives' 0x1016 consumer time of the master's heartbeat [ms], the master's TPDO
#: window [s] (max_missed_cycles of them in a row quick-stop the drives).
MASTER_HEARTBEAT_TIMEOUT_MS, TPDO_TIMEOUT_S = 1000, 0.5
COMMON = ["--duration", "30", "--set", f"timing.lockstep_timeout_s={TIMEOUT_S}",
          "--set", f"watchdog.command_cycles={WATCHDOG_CYCLES}",
          "--set", f"watchdog.measurement_cycles={WATCHDOG_CYCLES}"]
CIA402 = ["--config", str(CONFIG_DIR / "cia402-sim.toml"),
          "--set", f"cia402.tpdo_timeout_s={TPDO_TIMEOUT_S}",
          "--set", f"cia402.master_heartbeat_timeout_ms={MASTER_HEARTBEAT_TIMEOUT_MS}",
          "--set", "cia402.heartbeat_timeout_s=1.0"]
#: Which process a victim names: (the argv element that marks it, hil's name for it).
VICTIMS = {"plant": (b"plant", "plant"), "cia402-sim": (b"cia402-sim", "plant"),
           "controller": (b"controller", "controller"),
           "hub": (b"bridge.can.can_hub", "embedded CAN bus (bridge.can.can_hub)")}
START_TIMEOUT_S, RUN_TIMEOUT_S = 120.0, 180.0


@dataclass(frozen=True)
class Kill:
    number: int
    protocol: str  # smc-dbc | cia402
    victim: str  # a key of VICTIMS
    at_cycle: int  # SIGKILL once the controller has logged this many cycles

    @property
    def name(self) -> str:
        return f"{self.number}-{self.protocol}-{self.victim}-at-{self.at_cycle}"


def _kills() -> list[Kill]:
    """Ten seeded kills: every victim of each protocol, at random cycles."""
    rng = random.Random(SEED)
    plan = [("smc-dbc", v) for v in ("plant", "controller", "hub") for _ in range(2)]
    plan += [("cia402", "cia402-sim"), ("cia402", "cia402-sim"), ("cia402", "controller"),
             ("cia402", "hub")]
    return [Kill(i, p, v, rng.randint(30, 400)) for i, (p, v) in enumerate(plan)]


KILLS = _kills()


@dataclass
class Outcome:
    """What one chaos run left: hil's status and stderr, the processes it had, the kill time."""

    out: Path
    returncode: int
    stderr: str
    descendants: dict[int, bytes] = field(default_factory=dict)  # pid -> /proc start time
    killed_pid: int = 0
    t_kill: float = 0.0  # time.time() of the SIGKILL (the event logs' clock)
    unzipped_left: list[Path] = field(default_factory=list)  # FMU folders of its processes


def _children(pid: int) -> dict[int, list[bytes]]:
    """{pid: argv} of the processes whose parent is ``pid``."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found[int(entry.name)] = argv
    return found


def _start_time(pid: int) -> bytes | None:
    try:
        return Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()[19]
    except OSError:
        return None


def _rows(path: Path) -> int:
    return path.read_text().count("\n") - 1 if path.is_file() else 0


def _chaos_run(kill: Kill, root: Path) -> Outcome:
    out = root / kill.name
    args = [*COMMON, *(CIA402 if kill.protocol == "cia402" else [])]
    if kill.victim == "hub":  # the shipped configs' unix bus has no process to kill: the
        args += ["--set", "bus.embedded_server=hub"]  # hub has
    hil = subprocess.Popen([sys.executable, "-m", "smc_hil.cli", "hil", *args, "--out", str(out)],
                           cwd=REPO_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
    result = Outcome(out, -1, "")
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while _rows(out / "controller.csv") < kill.at_cycle and time.monotonic() < deadline:
            if hil.poll() is not None:
                break
            time.sleep(0.01)
        children = _children(hil.pid)
        result.descendants = {pid: _start_time(pid) for pid in children}
        marker = VICTIMS[kill.victim][0]
        victim = next((pid for pid, argv in children.items() if marker in argv), None)
        if victim is not None and hil.poll() is None:
            result.killed_pid, result.t_kill = victim, time.time()
            os.kill(victim, signal.SIGKILL)
        _, result.stderr = hil.communicate(timeout=RUN_TIMEOUT_S)
        result.returncode = hil.returncode
        # at once: the next FmuPlant anywhere (another run's start) would sweep them
        tmp = Path(tempfile.gettempdir())
        result.unzipped_left = [p for pid in result.descendants
                                for p in tmp.glob(unzip_prefix(pid) + "*")]
    finally:
        if hil.poll() is None:
            hil.kill()
            hil.wait()
    return result


@pytest.fixture(scope="module")
def chaos(tmp_path_factory) -> dict[str, Outcome]:
    """Every kill of KILLS, three runs at a time."""
    root = tmp_path_factory.mktemp("chaos")
    with ThreadPoolExecutor(max_workers=3) as pool:
        return dict(zip((k.name for k in KILLS), pool.map(lambda k: _chaos_run(k, root), KILLS)))


# -- reading what a run left -------------------------------------------------------------------
def _csv_rows(path: Path) -> list[dict[str, float]]:
    """Every row as floats: a row that is cut or not a number fails the test."""
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = list(reader)
    assert all(len(r) == len(header) for r in rows), f"{path}: a row with a wrong column count"
    return [{c: float(v) for c, v in zip(header, r) if v != ""} for r in rows]


def _events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def _states(path: Path) -> list[dict]:
    return [e for e in _events(path) if e["event"] == "state"]


def _last_command_cycle(trace: Path, near: int) -> int:
    """Cycle of the last HIL_CMD frame on the bus (its E2E counter k mod 256, unwrapped near
    ``near``)."""
    codec = cc.Codec(str(CONFIG_DIR / "smc_hil.dbc"), fd=False)
    cmd_id = codec.frame(cc.COMMAND).frame_id
    counter = [codec.counter_of(m) for m in can.BLFReader(str(trace))
               if m.arbitration_id == cmd_id][-1]
    return near - (near - counter) % COUNTER_MOD


# -- the checks, one test per kill -------------------------------------------------------------
@pytest.fixture(params=KILLS, ids=lambda k: k.name)
def run(request, chaos):
    kill = request.param
    result = chaos[kill.name]
    assert result.killed_pid, f"{kill.name}: the run ended before the kill:\n{result.stderr[-2000:]}"
    return kill, result


def test_hil_names_the_dead_process_in_one_line(run):
    kill, r = run
    assert r.returncode == exit_codes.FAILED
    lines = [ln for ln in r.stderr.splitlines() if "exited with status" in ln]
    assert lines == [f"smc-hil: {VICTIMS[kill.victim][1]} exited with status -9: killed by "
                     f"SIGKILL (see {r.out / ('can_server' if kill.victim == 'hub' else VICTIMS[kill.victim][1])}.log)"]
    assert "Traceback" not in r.stderr


def test_no_process_or_unzipped_fmu_is_left(run):
    _kill, r = run
    alive = [pid for pid, started in r.descendants.items() if _start_time(pid) == started]
    assert alive == []
    assert r.unzipped_left == []


def test_trace_and_every_csv_row_stay_readable(run):
    kill, r = run
    frames = list(can.BLFReader(str(r.out / "trace.blf")))
    assert len(frames) > kill.at_cycle  # at least one frame per cycle that ran
    assert len(_csv_rows(r.out / "controller.csv")) >= kill.at_cycle
    assert _csv_rows(r.out / "plant.csv")
    assert _csv_rows(r.out / "result.csv")
    assert json.loads((r.out / "metrics.json").read_text())["outcome"]


def test_survivor_reaches_its_safe_state_within_its_watchdog(run):
    kill, r = run
    check = {("smc-dbc", "controller"): _plant_watchdog, ("smc-dbc", "plant"): _controller_watchdog,
             ("smc-dbc", "hub"): _both_sides_bus_lost, ("cia402", "cia402-sim"): _master_quick_stop,
             ("cia402", "controller"): _drives_quick_stop, ("cia402", "hub"): _master_bus_lost}
    check[(kill.protocol, kill.victim)](r)


def _plant_watchdog(r: Outcome) -> None:
    """The plant's command watchdog: SAFE_ZERO exactly command_cycles cycles after the last
    command on the bus, and no earlier row safe."""
    plant = _csv_rows(r.out / "plant.csv")
    first_safe = next(row["k"] for row in plant if row.get("safe") == 1.0)
    last_cmd = _last_command_cycle(r.out / "trace.blf", int(first_safe))
    print(f"plant safe {first_safe - last_cmd:.0f} cycles after the last command "
          f"(watchdog {WATCHDOG_CYCLES}), {_cycles_since_kill(r, 'plant', 'SAFE_ZERO'):.1f} "
          f"lockstep timeouts after the kill")
    # A command on the trace that the controller never logged was being sent as the kill
    # landed: a node sends to the silent trace first, then to the plant, so the plant may
    # never have got it (seen once: trace 405, controller.csv 404, safe at 407).
    in_flight = last_cmd > max(row["k"] for row in _csv_rows(r.out / "controller.csv"))
    assert first_safe - last_cmd in ({WATCHDOG_CYCLES, WATCHDOG_CYCLES - 1} if in_flight
                                     else {WATCHDOG_CYCLES})
    assert [s["new"] for s in _states(r.out / "plant_events.jsonl")][:2] == ["RUNNING", "SAFE_ZERO"]


def _controller_watchdog(r: Outcome) -> None:
    """The controller's measurement watchdog: HOLD after measurement_cycles silent cycles, no
    cycle served after the kill."""
    hold = next(s for s in _states(r.out / "controller_events.jsonl") if s["new"] == "HOLD")
    print(f"controller HOLD: {hold['reason']} (watchdog {WATCHDOG_CYCLES}), "
          f"{_cycles_since_kill(r, 'controller', 'HOLD'):.1f} lockstep timeouts after the kill")
    assert hold["reason"] == f"no measurement for {WATCHDOG_CYCLES} cycles"
    assert hold["k"] == _csv_rows(r.out / "controller.csv")[-1]["k"]


def _both_sides_bus_lost(r: Outcome) -> None:
    """Bus gone: the plant latches SAFE_ZERO and the controller holds at the cycle it failed."""
    plant = _states(r.out / "plant_events.jsonl")
    safe = next(s for s in plant if s["new"] == "SAFE_ZERO")
    hold = next(s for s in _states(r.out / "controller_events.jsonl") if s["new"] == "HOLD")
    last_row = _csv_rows(r.out / "plant.csv")[-1]["k"]
    print(f"bus lost: plant safe at k {safe['k']} (last row {last_row:.0f}), controller HOLD at "
          f"k {hold['k']}")
    assert safe["reason"].startswith("bus lost: ") and hold["reason"].startswith("bus lost: ")
    assert 0 <= safe["k"] - last_row <= 1
    assert plant[-1]["new"] == "FINISHED"


def _master_quick_stop(r: Outcome) -> None:
    """A drive died: the master quick-stops after max_missed_cycles SYNCs without its TPDOs."""
    stop = next(s for s in _states(r.out / "controller_events.jsonl") if s["new"] == "SAFE_STOP")
    print(f"master SAFE_STOP: {stop['reason']}")
    assert stop["reason"].startswith("no complete TPDOs for 3 SYNCs in a row (each within "
                                     f"{TPDO_TIMEOUT_S * 1000:.0f} ms")


def _drives_quick_stop(r: Outcome) -> None:
    """The master died: no SYNC comes any more, so the drives' watchdog is their 0x1016
    heartbeat consumer (ms, not cycles); both take the 0x6007 reaction."""
    stats = json.loads((r.out / "plant_stats.json").read_text())
    print(f"drives: {stats['reactions']}")
    assert stats["drive_states"] == {"x": "QUICK STOP ACTIVE", "y": "QUICK STOP ACTIVE"}
    assert all(f"> 0x1016 {MASTER_HEARTBEAT_TIMEOUT_MS} ms" in why for why in stats["reactions"])


def _master_bus_lost(r: Outcome) -> None:
    """Bus gone: the CiA 402 master holds, the drives take their 0x6007 reaction at once."""
    hold = next(s for s in _states(r.out / "controller_events.jsonl") if s["new"] == "HOLD")
    stats = json.loads((r.out / "plant_stats.json").read_text())
    print(f"bus lost: master HOLD at k {hold['k']}; drives: {stats['reactions']}")
    assert hold["reason"].startswith("bus lost: ") and stats["ended"].startswith("bus lost: ")
    assert stats["drive_states"] == {"x": "QUICK STOP ACTIVE", "y": "QUICK STOP ACTIVE"}


def _cycles_since_kill(r: Outcome, side: str, state: str) -> float:
    """Lockstep timeouts between the kill and ``side`` entering ``state`` (for the report)."""
    event = next(s for s in _states(r.out / f"{side}_events.jsonl") if s["new"] == state)
    return (event["t_wall"] - r.t_kill) / TIMEOUT_S


# -- the trace writer: what is on disk is always a readable BLF file ---------------------------
class _NoView:
    k = 0

    def on_frame(self, msg: can.Message) -> None:
        pass


def test_trace_on_disk_is_readable_up_to_its_last_flush(tmp_path):
    """A kill of hil leaves trace.blf as the OS has it: after every frame, the bytes on disk
    are a BLF file that python-can's BLFReader reads without error, holding every frame up to
    the last flush (flush_s = 0: every frame)."""
    path, copy = tmp_path / "trace.blf", tmp_path / "on_disk.blf"
    monitor = TraceMonitor(path, _NoView(), flush_s=0.0)
    sent = [can.Message(timestamp=1000.0 + i * 1e-3, arbitration_id=0x100 + i % 3,
                        data=bytes([i % 256] * 8), is_extended_id=False) for i in range(300)]
    try:
        for i, msg in enumerate(sent, 1):
            monitor.on_message_received(msg)
            copy.write_bytes(path.read_bytes())  # what a SIGKILL would leave
            frames = list(can.BLFReader(str(copy)))
            assert [(m.arbitration_id, bytes(m.data)) for m in frames] == \
                [(m.arbitration_id, bytes(m.data)) for m in sent[:i]]
    finally:
        monitor.stop()
    assert len(list(can.BLFReader(str(path)))) == len(sent)
