"""User mistakes on every subcommand: one line on stderr, exit 2, no traceback, nothing written."""

import pytest

from smc_hil import REPO_ROOT
from smc_hil.cli import main

CASES = {
    "unknown scenario": (["simulate", "--scenario", "nope"], "unknown scenario 'nope'"),
    "unknown controller": (["simulate", "--scenario", "cartesian", "--controller", "foo"],
                           "--controller: unknown controller 'foo' (allowed: suboptimal"),
    "unknown --set key": (["simulate", "--scenario", "cartesian", "--set", "plant.mass=1"],
                          "--set: plant.mass: unknown key at plant (allowed: "),
    "wrong type": (["simulate", "--scenario", "cartesian", "--set", "plant.m1=abc"],
                   "--set: plant.m1: value 'abc' is not a float"),
    "negative rate": (["simulate", "--scenario", "cartesian", "--rate", "-5"],
                      "--rate: scenario.rate_hz: value -5.0 is below 1.0"),
    "parameter the FMU refuses": (
        ["simulate", "--scenario", "cartesian", "--set", "plant.mu_s=0.01"],
        "plant: rejected by the ConstrainedRobot FMU: parameter mu_s = 0.01 out of range"),
    "hil: missing config": (["hil", "--config", "/nonexistent/x.toml"],
                            "/nonexistent/x.toml: (file): no such file"),
    "hil: transport not allowed": (["hil", "--set", "bus.transport=udp_multicast"],
                                   "--set: bus.transport: value 'udp_multicast' is not allowed"),
    "hil: zero rate": (["hil", "--set", "timing.rate_hz=0"], "--set: timing.rate_hz: value 0.0"),
    "hil: controller cycle not allowed": (["hil", "--set", "timing.controller_cycle=fast"],
                                          "--set: timing.controller_cycle: value 'fast' is not allowed"),
    # an open bound is named as such ("not above"), and the flag, not the config file, is blamed
    "zero duration": (["simulate", "--scenario", "cartesian", "--duration", "0"],
                      "--duration: scenario.duration_s: value 0.0 is not above 0.0 (allowed: float > 0.0"),
    "hil: negative duration": (["hil", "--duration", "-1"],
                               "smc-hil: --duration: run.duration_s: value -1.0 is below 0.0"),
    "hil: zero duration": (["hil", "--duration", "0"],
                           "smc-hil: --duration: run.duration_s: value 0.0 is not above 0.0"),
    # the bus is opened once before --out is created: no trace.blf left behind (a name no
    # kernel has, so the test means the same with and without vcan)
    "hil: socketcan bus that cannot be opened": (
        ["hil", "--config", "hil_configs/vcan.toml", "--set", "bus.channel=vcan_absent9"],
        "smc-hil: cannot open socketcan bus vcan_absent9: "),
    "hil: simulated drives refused on a real bus": (
        ["hil", "--config", "hil_configs/examples/cia402-two-drives.toml"],
        "socketcan 'can0' is a real bus and `hil` would put simulated drives on it"),
    "check-config: a scenario's goal out of range": (
        ["check-config", "hil_configs/scenarios/cartesian.toml", "--set", "goals.q1_tol=-1"],
        "--set: goals.q1_tol: value -1.0 is below 0.0"),
    "check-config: --set on the FMU export experiment": (
        ["check-config", "hil_configs/export-fmus.toml", "--set", "experiment.rel_tol=1"],
        "--set: hil_configs/export-fmus.toml is the FMU export experiment; edit the file"),
    "export: not a run folder": (["export", "/nonexistent/run"],
                                 "/nonexistent/run: not a run folder (no such directory)"),
    "export: no result.csv": (["export", "hil_configs"], "hil_configs: no result.csv"),
    "export: unknown format": (["export", "hil_configs", "--format", "xls"],
                               "--format: value 'xls' is not allowed (allowed: mf4, parquet, csv)"),
    "report: no result.csv": (["report", "hil_configs"], "hil_configs: no result.csv"),
}


@pytest.mark.parametrize("argv, message", CASES.values(), ids=CASES.keys())
def test_user_mistake_is_one_line_exit_2_and_writes_nothing(argv, message, tmp_path, capsys,
                                                            monkeypatch):
    monkeypatch.chdir(REPO_ROOT)
    out = tmp_path / "out"
    extra = [] if argv[0] == "check-config" else ["--out", str(out)]
    status = main(argv + extra)
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith("smc-hil: ") and err.count("\n") == 1, err
    assert message in err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("command", [["simulate", "--scenario", "cartesian"], ["build-fmu"],
                                     ["export-fmus"], ["hil"]])
def test_unwritable_out_dir_is_a_user_error(command, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(command + ["--out", str(blocker / "sub")]) == 2
    assert "--out: cannot create" in capsys.readouterr().err
