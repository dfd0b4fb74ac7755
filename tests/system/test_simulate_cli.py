"""``smc-hil simulate`` on the command line: outputs, and one-line errors that write nothing."""

import json

import pytest

from smc_hil import exit_codes
from smc_hil.cli import main


@pytest.mark.parametrize("argv, message", [
    (["--scenario", "cartesan"], "smc-hil: unknown scenario 'cartesan' (allowed: cartesian, "),
    (["--scenario", "cartesian", "--controller", "lqr"],
     "smc-hil: --controller: unknown controller 'lqr' (allowed: suboptimal, super-twisting, smc1, pid)"),
    (["--scenario", "cartesian", "--set", "suboptimal.VM1=3"],
     "smc-hil: --set: suboptimal.VM1: unknown key at suboptimal (allowed: V_M1, V_M2, "),
    (["--scenario", "cartesian", "--set", "suboptimal.V_M1=fast"],
     "smc-hil: --set: suboptimal.V_M1: value 'fast' is not a float (allowed: float > 0.0 [N/s])"),
    (["--scenario", "cartesian", "--rate", "0"],
     "smc-hil: --rate: scenario.rate_hz: value 0.0 is below 1.0 (allowed: float >= 1.0"),
    (["--scenario", "cartesian", "--fmi", "1.0"],
     "smc-hil: --fmi: scenario.fmi_version: value '1.0' is not allowed (allowed: 2.0, 3.0)"),
    (["--scenario", "cartesian", "--set", "noequals"], "smc-hil: --set: noequals: expected key=value"),
])
def test_user_mistakes_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert main(["simulate", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1
    assert not out.exists()


def test_short_run_writes_csv_metrics_and_figures(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["simulate", "--scenario", "cartesian", "--duration", "0.2", "--rate", "2000",
            "--set", "suboptimal.V_M1=70", "--out", str(out), "--no-progress"]
    assert main(argv) == exit_codes.NOT_CONVERGED  # 0.2 s: the goals' window is all transient
    header = (out / "result.csv").read_text().splitlines()[0].split(",")
    assert header[:11] == ["time", "q1", "q1_ref", "q1_dot", "lambda", "lambda_ref", "u1", "u2",
                           "s1", "s2", "stuck"]
    assert len((out / "result.csv").read_text().splitlines()) == 1 + 401
    m = json.loads((out / "metrics.json").read_text())
    for key in ("final_q1", "final_q1_ref", "final_lambda", "final_lambda_ref",
                "max_abs_s1_after_1s", "max_abs_s2_after_1s", "max_abs_q1_err_last_1s",
                "max_abs_lambda_err_last_1s", "max_abs_du1_per_step", "trapping_points",
                "vm_conditions_ok"):
        assert key in m
    assert m["rate_hz"] == 2000.0 and m["duration_s"] == 0.2 and m["overrides"][0] == "suboptimal.V_M1=70"
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["controls.png", "q1_lambda.png",
                                                                   "sliding.png"]


def test_drive_scenario_uses_its_own_column_names(tmp_path):
    out = tmp_path / "d"
    assert main(["simulate", "--scenario", "friction-1dof", "--controller", "smc1",
                 "--duration", "0.1", "--out", str(out), "--no-progress"]) == exit_codes.NOT_CONVERGED
    header = (out / "result.csv").read_text().splitlines()[0]
    assert header.startswith("time,x1,x1_ref,x2,u,s,stuck")
    assert json.loads((out / "metrics.json").read_text())["controller"] == "smc1"


@pytest.mark.parametrize("kind, shown", [("suboptimal", True), ("pid", False), ("smc1", False)])
def test_summary_line_names_the_vm_conditions_only_for_the_suboptimal_law(tmp_path, capsys,
                                                                            kind, shown):
    """The V_M conditions are the sub-optimal algorithm's; printed for PID they mean nothing."""
    main(["simulate", "--scenario", "cartesian", "--controller", kind, "--duration", "0.05",
          "--out", str(tmp_path / kind), "--no-progress"])
    assert ("vm_conditions_ok=" in capsys.readouterr().out) is shown
