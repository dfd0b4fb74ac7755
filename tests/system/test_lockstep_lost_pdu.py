"""Lockstep: a command the plant has seen rejected is a missed cycle at once (issue 22, item 6).

In lockstep the controller answers each measurement with exactly one command, so a frame of the
command ID that fails its CRC while the plant waits for CMD(k) *is* CMD(k), lost: the plant counts
the cycle without a command and steps on, instead of waiting ``timing.lockstep_timeout_s`` for a
frame that will not come. The timeout is set far above what the run takes, so a plant that still
waited would make the run last at least one timeout per corrupted command.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from smc_hil import exit_codes

TIMEOUT_S = 120.0  # lockstep_timeout_s: one wait of it takes the run past the bound below


def test_corrupted_commands_cost_no_lockstep_timeout(tmp_path):
    argv = [sys.executable, "-m", "smc_hil.cli", "hil", "--duration", "0.3",
            "--set", "faults.seed=3", "--set", "faults.sides=controller",
            "--set", "faults.corrupt_rate=0.02", "--set", f"timing.lockstep_timeout_s={TIMEOUT_S}",
            "--out", str(tmp_path)]
    t0 = time.monotonic()
    # its own session: a run that overstays is stopped with its plant, controller and bus
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:  # a plant that waits out one timeout fails here, after TIMEOUT_S + 60 s
        _, err = proc.communicate(timeout=TIMEOUT_S + 60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.communicate()
        pytest.fail(f"over {TIMEOUT_S + 60:.0f} s: the plant waited out a lockstep timeout")
    wall_s = time.monotonic() - t0
    assert proc.returncode in (exit_codes.OK, exit_codes.NOT_CONVERGED), err
    timing = json.loads((tmp_path / "metrics.json").read_text())["timing"]
    injected = timing["faults"]["controller.corrupt"]
    assert injected > 0  # the seed gives corrupted commands: the test means something
    assert timing["frames_rejected"]["plant.corrupted"] == injected
    assert timing["cycles"] == 300  # every cycle ran, the lost ones as cycles without a command
    assert wall_s < TIMEOUT_S, f"{wall_s:.1f} s: the plant waited out a lockstep timeout"
