"""Ctrl-C on a sweep is one line, not the Dask workers' tracebacks (issue 22, item 10).

A terminal sends SIGINT to the whole foreground process group, so the LocalCluster's worker
processes got it too and each printed its KeyboardInterrupt. The test does what the terminal
does: the sweep in its own process group with SIGINT at its default, SIGINT to the group once
the first results are on disk.
"""

import os
import signal
import subprocess
import sys
import time

import pytest

from smc_hil import REPO_ROOT


def _as_a_terminal_would() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)  # a background job may have it ignored
    os.setsid()


@pytest.mark.slow
def test_ctrl_c_on_a_sweep_prints_the_one_line_and_no_traceback(tmp_path):
    out = tmp_path / "smoke"
    proc = subprocess.Popen(
        [sys.executable, "-m", "smc_hil.cli", "sweep", "--spec", "hil_configs/sweeps/smoke.toml",
         "--out", str(out), "--workers", "2", "--no-progress"], cwd=REPO_ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_as_a_terminal_would)
    deadline = time.monotonic() + 300
    while not list((out / "results").glob("part-*.parquet")) and proc.poll() is None:
        assert time.monotonic() < deadline, "no result within 300 s"
        time.sleep(0.2)
    if proc.poll() is not None:
        pytest.skip("the sweep ended before it could be interrupted (a very fast machine)")
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the sweep and every worker process
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert lines[0].startswith("smc-hil: sweep interrupted: ") and "--resume continues" in lines[0]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert len(lines) <= 2, err  # the sweep's line and the CLI's "interrupted"
