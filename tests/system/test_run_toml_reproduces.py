"""A hil run is reproduced from its run.toml (bridge/config/run_config.py): real processes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bridge.config.run_config import RUN_CONFIG


@pytest.mark.slow
def test_a_hil_run_is_reproduced_from_its_run_toml(tmp_path):
    """Lockstep is deterministic: the rerun from run.toml gives result.csv byte for byte."""
    first, second = tmp_path / "a", tmp_path / "b"
    cmd = [sys.executable, "-m", "smc_hil.cli", "hil", "--duration", "0.1",
           "--set", "suboptimal.V_M1=70"]
    subprocess.run(cmd + ["--out", str(first)], check=False, capture_output=True, timeout=300)
    assert (first / RUN_CONFIG).is_file(), "hil wrote no run.toml"
    rerun = [sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(first / RUN_CONFIG),
             "--out", str(second)]
    subprocess.run(rerun, check=False, capture_output=True, timeout=300)
    assert (second / "result.csv").read_bytes() == (first / "result.csv").read_bytes()
    assert "V_M1 = 70" in (second / "scenario" / "cartesian.toml").read_text()
