"""Which path serves the smc-dbc controller's cycle (issue 21): the compiled kernel of
bridge/protocols/smc_dbc/cycle_kernel.py where it can, else today's Python path, said once.
(The lockstep==simulate runs of both paths are in test_hil.py.) Each test starts `hil`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from smc_hil import exit_codes

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]
RUN_TIMEOUT_S = 600.0
LINE = "smc-hil: controller: cycle in Python: "


def run_hil(out: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    proc = subprocess.run([*SMC_HIL, "hil", "--out", str(out), *args], capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S)
    metrics = out / "metrics.json"
    return proc, json.loads(metrics.read_text())["timing"] if metrics.is_file() else {}


FALLBACKS = {
    # a measured command (u2 of the adaptive law, echoed by identity): not compiled
    "adaptive law": (["--set", "surfaces.adaptive=true"],
                     "measured command u2 (an echo) is not compiled"),
    # the controller FMU (its own C law, through FMI): the kernel serves controller/'s laws only
    "controller FMU": (["--set", "controller.fmu=SmcController"],
                       "controller FmuController has no C law (controller/ laws only)"),
}


@pytest.mark.parametrize("args, why", FALLBACKS.values(), ids=FALLBACKS.keys())
def test_a_run_the_kernel_cannot_serve_falls_back_and_says_so_once(tmp_path, args, why):
    proc, timing = run_hil(tmp_path, "--duration", "0.2", *args)
    assert proc.returncode in (exit_codes.OK, exit_codes.NOT_CONVERGED), proc.stderr[-2000:]
    assert timing["controller_path"] == f"python: {why}"
    assert timing["controller_path_cycles"] is None
    log = (tmp_path / "controller.log").read_text()
    assert log.count(LINE) == 1 and f"{LINE}{why}\n" in log, log[-2000:]


def test_realtime_cycles_are_served_by_the_kernel(tmp_path):
    """1 s at 1 kHz over the unix bus: the kernel takes the measurements and answers them in
    the same call (the exit status depends on this loaded machine's deadlines and 1 s of transient: 0, 5 or 6)."""
    proc, timing = run_hil(tmp_path, "--config", "hil_configs/realtime.toml", "--duration", "1")
    assert proc.returncode in (exit_codes.OK, exit_codes.DEADLINES, exit_codes.NOT_CONVERGED), \
        proc.stderr[-2000:]
    assert timing["controller_path"] == "compiled"
    taken = timing["controller_path_cycles"]
    assert taken["python"] >= 1  # the first measurement, the start handshake's
    assert taken["kernel"] >= 0.95 * timing["cycles"], taken
    assert sum(timing["frames_rejected"].values()) == 0
    assert timing["commands"]["on_time"] >= 0.9 * timing["cycles"], timing["commands"]
