"""``[controller] fmu = ...``: the controller process steps the SmcController FMU (the C law)
instead of the Python controller, over CAN; a lockstep run equals ``simulate`` (the Python law
in process) sample by sample, bit for bit. Each run starts real OS processes (kept short)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from fixtures_bridge import assert_equals_simulate, rows

from fmu_src.build import ensure_fmu
from smc_hil import CONFIG_DIR, exit_codes

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]
RUN_TIMEOUT_S = 600.0


def config_with(tmp_path: Path, scenario: str, controller: str) -> Path:
    """default.toml with another scenario and a [controller] table."""
    text = (CONFIG_DIR / "default.toml").read_text().replace('scenario = "cartesian"',
                                                               f'scenario = "{scenario}"')
    path = tmp_path / "hil.toml"
    path.write_text(text + "\n[controller]\n" + controller + "\n")
    return path


def run_hil(out: Path, config: Path, duration: float) -> subprocess.CompletedProcess:
    return subprocess.run([*SMC_HIL, "hil", "--config", str(config), "--duration", str(duration),
                           "--out", str(out)], capture_output=True, text=True, timeout=RUN_TIMEOUT_S)


@pytest.mark.parametrize("scenario, controller", [
    ("cartesian", 'fmu = "SmcController"\nfmi_version = "3.0"'),
    ("cartesian-adaptive", 'fmu = "ctrl/SmcController.fmu"'),     # a file, FMI 2, relative
])
def test_lockstep_hil_with_the_controller_fmu_equals_simulate(tmp_path, scenario, controller):
    (tmp_path / "ctrl").mkdir()
    shutil.copy(ensure_fmu("SmcController", "2.0"), tmp_path / "ctrl" / "SmcController.fmu")
    config = config_with(tmp_path, scenario, controller)
    out = tmp_path / "run"
    proc = run_hil(out, config, 0.3)
    assert proc.returncode == exit_codes.NOT_CONVERGED, proc.stderr[-2000:]   # 0.3 s: transient
    assert_equals_simulate(out, str(config), 0.3)
    ctrl = rows(out / "controller.csv")
    if scenario == "cartesian-adaptive":   # the echo reached the C law: its estimates moved
        assert ctrl[-1]["gbar_hat"] != ctrl[0]["gbar_hat"]
    run_toml = (out / "run.toml").read_text()
    assert "[controller]" in run_toml


@pytest.mark.parametrize("controller, message", [
    ('fmu = "nowhere.fmu"', r"controller.fmu: value 'nowhere.fmu': no such file \(allowed: "
                            r"'SmcController' or the path of an SmcController .fmu\)"),
    ('fmu = "plant.fmu"', r"controller.fmu: value 'plant.fmu' is the FMU 'ConstrainedRobot' "
                          r"\(allowed: an SmcController FMU\)"),
    ('fmu = "plant.fmu"\nfmi_version = "3.0"', r"controller.fmi_version: only for fmu = 'SmcController'"),
    ('fmu = "SmcController"\nfmi_version = "4.0"', r"controller.fmi_version: value '4.0'"),
])
def test_a_wrong_controller_table_is_one_line_and_exit_2(tmp_path, controller, message):
    shutil.copy(ensure_fmu("ConstrainedRobot", "2.0"), tmp_path / "plant.fmu")
    config = config_with(tmp_path, "cartesian", controller)
    proc = subprocess.run([*SMC_HIL, "check-config", str(config)], capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    err = proc.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert re.search(message, err), err
