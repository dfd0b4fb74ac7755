"""HIL runs over CAN: lockstep equals the in-process loop sample by sample, trace after SIGTERM,
watchdogs when the other process is killed. Each test starts real OS processes (kept short)."""

from __future__ import annotations

import collections
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from fixtures_bridge import assert_equals_simulate, rows

from bridge.can import codec as cc
from smc_hil import exit_codes

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]
#: Generous: the same tests run ~25x slower inside the CI VM [s].
RUN_TIMEOUT_S = 600.0


def run_hil(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SMC_HIL, "hil", "--out", str(out), *args], capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S)


def assert_converging(out: Path) -> None:
    result = rows(out / "result.csv")
    s1 = np.abs([r["s1"] for r in result if "s1" in r])
    half = len(s1) // 2
    assert s1[half:].max() < 0.05 * s1[:half].max()
    assert abs(result[-1]["q1"] - result[-1]["q1_ref"]) < 1e-3


#: timing.controller_cycle -> the controller_path metrics.json reports (issue 21: the compiled
#: cycle of bridge/protocols/smc_dbc/cycle_kernel.py, and the Python path it falls back to)
CONTROLLER_PATHS = {"auto": "compiled", "python": 'python: timing.controller_cycle = "python"'}


def assert_path(out: Path, cycle: str, n: int) -> None:
    """The run took the path of ``cycle``; compiled: every measurement after the first (the
    start handshake's, decoded in Python) taken by the kernel."""
    timing = json.loads((out / "metrics.json").read_text())["timing"]
    assert timing["controller_path"] == CONTROLLER_PATHS[cycle]
    if cycle == "auto":
        assert timing["controller_path_cycles"] == {"kernel": n - 1, "python": 1}


@pytest.mark.parametrize("cycle", sorted(CONTROLLER_PATHS))
def test_lockstep_over_embedded_equals_in_process_loop(tmp_path, cycle):
    proc = run_hil(tmp_path, "--duration", "0.5", "--set", f"timing.controller_cycle={cycle}")
    # 0.5 s is all transient: the run says so (exit 6), the lockstep equality is the subject
    assert proc.returncode == exit_codes.NOT_CONVERGED, proc.stderr[-2000:]
    assert_equals_simulate(tmp_path, None, 0.5)
    assert_path(tmp_path, cycle, 501)
    assert_converging(tmp_path)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["timing"]["cycles"] == 500 and metrics["timing"]["deadline_misses"] == 0
    assert sum(metrics["timing"]["frames_rejected"].values()) == 0
    assert metrics["timing"]["round_trip_us"]["p50_us"] > 0


@pytest.mark.parametrize("cycle", sorted(CONTROLLER_PATHS))
def test_lockstep_with_can_fd_over_embedded_equals_in_process_loop(tmp_path, cycle):
    """``bus.fd = true``: the DBC's frames go as CAN FD with bit-rate switch (the hub forwards
    the FD flags), and the run still equals simulate bit for bit."""
    proc = run_hil(tmp_path, "--duration", "0.2", "--set", "bus.fd=true",
                   "--set", f"timing.controller_cycle={cycle}")
    assert proc.returncode == exit_codes.NOT_CONVERGED, proc.stderr[-2000:]
    assert_equals_simulate(tmp_path, None, 0.2)
    assert_path(tmp_path, cycle, 201)
    frames = list(can.BLFReader(str(tmp_path / "trace.blf")))
    assert all(m.is_fd and m.bitrate_switch for m in frames)
    codec = cc.Codec(fd=True)
    ids = collections.Counter(m.arbitration_id for m in frames)
    per_cycle = {codec.frame(n).frame_id: n for n in codec.cycle_frames()}
    # two frames per cycle: y(t_0) .. y(t_200) and the commands answering each
    assert {per_cycle[i]: n for i, n in ids.items() if i in per_cycle} == \
        {"HIL_MEAS_FD": 201, "HIL_CMD": 201}
    assert set(ids) - set(per_cycle) <= {codec.frame(n).frame_id for n in cc.STATUS_FRAMES}
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert sum(metrics["timing"]["frames_rejected"].values()) == 0


@pytest.mark.vcan
def test_lockstep_over_socketcan_equals_in_process_loop(tmp_path, vcan_channel):
    config = str(Path(cc.DEFAULT_DBC).parent / "vcan.toml")
    proc = run_hil(tmp_path, "--config", config, "--duration", "0.5",
                   "--set", f"bus.channel={vcan_channel}")
    assert proc.returncode == exit_codes.NOT_CONVERGED, proc.stderr[-2000:]  # 0.5 s: transient
    assert_equals_simulate(tmp_path, config, 0.5)
    assert_converging(tmp_path)


def _wait_rows(path: Path, n: int, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file() and path.read_text().count("\n") > n:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {n} rows")


def test_sigterm_stops_both_and_flushes_a_decodable_trace(tmp_path):
    proc = subprocess.Popen([*SMC_HIL, "hil", "--out", str(tmp_path), "--duration", "5"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _wait_rows(tmp_path / "plant.csv", 200)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 128 + signal.SIGTERM
    proc.stderr.close()
    db = cantools.database.load_file(str(cc.DEFAULT_DBC))
    frames = list(can.BLFReader(str(tmp_path / "trace.blf")))
    head = db.get_message_by_name(cc.Codec().measurement_pdu)
    counters = [db.decode_message(m.arbitration_id, m.data)["counter"] for m in frames
                if m.arbitration_id == head.frame_id]  # the cycle identity, k mod 256
    assert len(counters) >= 200 and counters == [k % 256 for k in range(len(counters))]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["timing"]["stopped_by"] == "SIGTERM"
    assert 200 <= metrics["timing"]["cycles"] < 5000


@pytest.fixture
def pair(tmp_path):
    """Plant + controller started by hand on the default config's unix bus (a directory, no
    server), so a test can kill one of them."""
    args = ["--duration", "1", "--out", str(tmp_path), "--set", f"bus.channel={tmp_path / 'bus'}",
            "--set", "timing.lockstep_timeout_s=0.2", "--set", "watchdog.command_cycles=3",
            "--set", "watchdog.measurement_cycles=3"]
    procs = {}
    try:
        procs["controller"] = subprocess.Popen([*SMC_HIL, "controller", *args])
        _wait_rows(tmp_path / "controller_events.jsonl", 0)
        procs["plant"] = subprocess.Popen([*SMC_HIL, "plant", *args])
        yield procs
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()


def events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_plant_goes_safe_when_the_controller_is_killed(tmp_path, pair):
    _wait_rows(tmp_path / "plant.csv", 100)
    pair["controller"].kill()
    assert pair["plant"].wait(60) == exit_codes.WENT_SAFE  # ran every cycle, but went safe
    safe = [e for e in events(tmp_path / "plant_events.jsonl") if e.get("new") == "SAFE_ZERO"]
    assert len(safe) == 1
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    assert stats["safe_reason"] == "watchdog: no valid command for 3 cycles"
    plant = rows(tmp_path / "plant.csv")
    first_safe = next(i for i, r in enumerate(plant) if r.get("safe") == 1.0)
    # The safe action is applied at most command_cycles cycles after the last command.
    assert all(plant[i]["safe"] == 0.0 for i in range(first_safe))
    # The controller logs a row right after sending its command: a kill in between leaves
    # the last command sent unlogged (+1).
    last_cmd = max(int(r["k"]) for r in rows(tmp_path / "controller.csv"))
    assert int(plant[first_safe]["k"]) - last_cmd <= 3 + 1
    assert all(r["u1_applied"] == 0.0 and r["u2_applied"] == 0.0 for r in plant[first_safe:])
    assert len(plant) == 1001  # the plant ran every cycle, safe ones without waiting


def test_controller_holds_when_the_plant_is_killed(tmp_path, pair):
    _wait_rows(tmp_path / "controller.csv", 100)
    pair["plant"].kill()
    assert pair["controller"].wait(60) == 3
    kinds = [(e["event"], e.get("new")) for e in events(tmp_path / "controller_events.jsonl")]
    assert ("state", "HOLD") in kinds and ("gave_up", None) in kinds
    assert kinds.index(("state", "HOLD")) < kinds.index(("gave_up", None))
    stats = json.loads((tmp_path / "controller_stats.json").read_text())
    assert stats["final_state"] == "FINISHED" and stats["cycles"] >= 100
