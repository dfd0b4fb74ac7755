"""`smc-hil check-config` accepts every config file the project ships: HIL configs and their
examples, the scenarios, the FMU export experiment, the sweep specs and the sweep engine's
defaults (each kind against its own schema)."""

import pytest

from smc_hil import CONFIG_DIR, REPO_ROOT
from smc_hil.cli import main

SHIPPED = sorted(str(p.relative_to(REPO_ROOT)) for p in CONFIG_DIR.glob("**/*.toml"))
CASES = SHIPPED


def test_every_kind_of_config_is_shipped():
    kinds = {p.split("/")[1] if p.count("/") > 1 else "top" for p in SHIPPED}
    assert {"top", "examples", "scenarios"} <= kinds and "hil_configs/export-fmus.toml" in SHIPPED


@pytest.mark.parametrize("path", CASES)
def test_check_config_accepts_shipped_file(path, capsys, monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    status = main(["check-config", path])
    out, err = capsys.readouterr()
    assert (status, err) == (0, "")
    assert out.startswith(f"# {path} (") and "resolved)" in out.splitlines()[0]


@pytest.mark.parametrize("path, kind_line", [
    ("hil_configs/scenarios/friction-1dof.toml", "# vm_conditions_ok = True"),
    ("hil_configs/export-fmus.toml", "experiment.step_size_s = 0.001  # s"),
    ("hil_configs/default.toml", "# bus load of 3 frames/cycle"),
])
def test_each_kind_is_checked_against_its_own_schema(path, kind_line, capsys, monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    assert main(["check-config", path]) == 0
    assert kind_line in capsys.readouterr().out
