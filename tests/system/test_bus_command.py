"""``smc-hil bus`` (issue 20): the embedded bus alone; the plant and the controller started by
hand with the ``--set`` it prints run a whole lockstep run on it; Ctrl-C stops it (exit 0)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import can
import pytest

from bridge.can import codec as cc

REPO = Path(__file__).resolve().parents[2]
SMC = [sys.executable, "-m", "smc_hil.cli"]


def _start_bus(*sets: str) -> tuple[subprocess.Popen, list[str]]:
    """``smc-hil bus`` with ``sets``; returns the process and the lines it printed once up."""
    proc = subprocess.Popen([*SMC, "bus", *(x for s in sets for x in ("--set", s))], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line.rstrip("\n"))
        if line.startswith("foreign python-can clients:"):
            lines += [proc.stdout.readline().rstrip("\n")]
            return proc, lines
    raise AssertionError(f"smc-hil bus printed no instructions: {proc.stderr.read()}")


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err


def _join_sets(lines: list[str]) -> list[str]:
    line = next(x for x in lines if x.startswith("join with: "))
    return re.findall(r"--set (\S+)", line)


def test_plant_and_controller_started_by_hand_run_on_the_bus(tmp_path):
    bus, lines = _start_bus()
    try:
        sets = _join_sets(lines)
        assert len(sets) == 1 and sets[0].startswith("bus.channel=")
        directory = Path(sets[0].split("=", 1)[1])
        assert directory.is_dir()
        args = [x for s in sets for x in ("--set", s)] + ["--duration", "0.05"]
        ctrl = subprocess.Popen([*SMC, "controller", *args, "--out", str(tmp_path / "c")],
                                cwd=REPO, stderr=subprocess.PIPE, text=True)
        plant = subprocess.run([*SMC, "plant", *args, "--out", str(tmp_path / "p")], cwd=REPO,
                               capture_output=True, text=True, timeout=300)
        _, ctrl_err = ctrl.communicate(timeout=300)
    finally:
        status, err = _stop(bus)
    assert plant.returncode == 0, plant.stderr[-2000:]
    assert ctrl.returncode == 0, ctrl_err[-2000:]
    stats = json.loads((tmp_path / "p" / "plant_stats.json").read_text())
    assert stats["cycles"] == stats["cycles_planned"] == 50
    assert status == 0 and "stopped" in err
    assert not directory.exists()  # the bus's own directory is gone with it


def test_the_hub_variant_prints_a_port_a_foreign_client_joins():
    bus, lines = _start_bus("bus.embedded_server=hub")
    try:
        assert _join_sets(lines)[0].startswith("bus.port=")
        call = lines[-1].strip()
        url = re.search(r'channel="([^"]+)"', call).group(1)
        assert call.startswith('can.Bus(interface="remote"') and url.startswith("ws://127.0.0.1:")
        with can.Bus(interface="remote", channel=url) as a, \
                can.Bus(interface="remote", channel=url) as b:
            msg = cc.Codec().encode(cc.CTRL_STATUS, {"state": 6, "cycle_index": 0})
            a.send(msg)
            got = b.recv(10.0)
        assert got is not None and bytes(got.data) == bytes(msg.data)
    finally:
        status, _ = _stop(bus)
    assert status == 0


def test_a_bus_that_is_not_embedded_is_one_line_exit_2():
    proc = subprocess.run([*SMC, "bus", "--set", "bus.transport=socketcan",
                           "--set", "bus.channel=vcan0"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "bus.transport" in proc.stderr \
        and "embedded" in proc.stderr
