"""The pytest plugin of smc-hil (issue 18): fixtures hil/sim, the criteria and their messages,
JUnit properties, the run cache, skipping on an absent bus, ``smc-hil test`` with JUnit XML
valid against Jenkins' schema (tests/data/jenkins-junit.xsd) and parsed back with junitparser,
and two xdist workers running the same HIL job at once without clashing.

Every inner suite runs real jobs (``smc-hil simulate`` / ``smc-hil hil`` subprocesses), kept
short: simulate at 1 kHz for 1.5 s, HIL for 0.3 s.
"""

from __future__ import annotations

import importlib.metadata
import subprocess
import sys
import tomllib
from pathlib import Path

import junitparser
import pytest
from junitparser import xunit2  # pytest's flavour: <properties> in <testcase> too
from lxml import etree

from smc_hil.acceptance import RunError, Runner, parse_bus
from smc_hil.acceptance_cli import to_suite_properties

pytest_plugins = ["pytester"]

XSD = Path(__file__).parents[1] / "data" / "jenkins-junit.xsd"

#: An inner suite on simulate runs: passing criteria, failing ones, a user error, the cache.
SIM_SUITE = '''
from smc_hil.acceptance import (Run, assert_chattering_below, assert_converged,
                                assert_deadlines, assert_tracking)

NOMINAL = dict(scenario="cartesian", rate=1000, duration=1.5)

def test_nominal_meets_the_papers_criteria(sim):
    run = sim.run(**NOMINAL)
    assert isinstance(run, Run) and run.exit_code == 0 and run.converged
    assert list(run.series.columns[:3]) == ["time", "q1", "q1_ref"]
    assert len(run.series) == 1501
    assert_converged(run, within_s=1.0)
    assert_tracking(run)
    assert_chattering_below(run)

def test_same_job_again_is_cached(sim):
    assert sim.run(**NOMINAL).exit_code == 0

def test_tight_tracking_fails_naming_figure_limit_window(sim):
    assert_tracking(sim.run(**NOMINAL), q1_tol=1e-12)

def test_deadlines_of_a_run_without_them_fail(sim):
    assert_deadlines(sim.run(**NOMINAL))

def test_first_order_smc_chatters_beyond_the_bound(sim):
    assert_chattering_below(sim.run(scenario="cartesian", controller="smc1", rate=1000,
                                    duration=1.5))

def test_user_error_is_one_line(sim):
    sim.run(scenario="cartesian", set={"suboptimal.V_M1": "fast"}, duration=0.1)
'''

#: A HIL test for a bus that is not there.
ABSENT_BUS_SUITE = '''
def test_needs_the_bus(hil):
    hil.run(duration=0.3)
    raise AssertionError("ran without its bus")
'''

#: The same HIL job on each xdist worker (``--dist each``) at the same time.
XDIST_SUITE = '''
from smc_hil.acceptance import assert_converged

def test_short_hil_run(hil):
    run = hil.run(duration=0.3)
    assert run.timing["cycles"] == run.timing["cycles_planned"] == 300, run.reason
    assert run.exit_code == 6, run.reason      # 0.3 s < goals.window_s: cannot converge
    names = {f.name for f in run.trace}        # trace.blf decoded with the DBC
    assert {"HIL_MEAS", "HIL_MEAS_EXT", "HIL_CMD"} <= names, names
    assert_converged(run)
'''


def _cases(path: Path) -> dict[str, xunit2.TestCase]:
    xml = xunit2.JUnitXml.fromfile(str(path))
    return {case.name: case for suite in xml for case in suite}


def _cases_list(path: Path) -> list[xunit2.TestCase]:
    return [case for suite in xunit2.JUnitXml.fromfile(str(path)) for case in suite]


def _properties(case) -> dict[str, str]:
    return {p.name: p.value for p in case.properties()}


def _failure(case) -> str:
    return " ".join(r.message or "" for r in case.result if isinstance(r, junitparser.Failure))


def _valid(path: Path) -> tuple[bool, str]:
    schema = etree.XMLSchema(etree.parse(str(XSD)))
    ok = schema.validate(etree.parse(str(path)))
    return ok, str(schema.error_log.last_error)


def test_plugin_is_installed_through_the_pytest11_entry_point(pytester):
    points = {e.name: e.value for e in importlib.metadata.entry_points(group="pytest11")}
    assert points.get("smc_hil") == "smc_hil.pytest_plugin"
    result = pytester.runpytest("--help")
    result.stdout.fnmatch_lines(["*--hil-config=FILE*", "*--hil-bus=KIND*", "*--hil-out=DIR*"])


@pytest.fixture(scope="module")
def sim_suite(tmp_path_factory):
    """The inner simulate suite, run once (a subprocess pytest: its own plugin instance)."""
    root = tmp_path_factory.mktemp("sim_suite")
    (root / "test_inner_sim.py").write_text(SIM_SUITE)
    junit, out = root / "junit.xml", root / "runs"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q",
                           "-o", "junit_family=xunit2", f"--junitxml={junit}",
                           f"--hil-out={out}", str(root / "test_inner_sim.py")],
                          check=False, capture_output=True, text=True, cwd=root,
                          timeout=900)
    return proc, junit, out


def test_runs_pass_and_fail_by_the_criteria(sim_suite):
    proc, junit, _ = sim_suite
    assert proc.returncode == 1, proc.stdout[-3000:]
    cases = _cases(junit)
    passed = {n for n, c in cases.items() if c.is_passed}
    assert passed == {"test_nominal_meets_the_papers_criteria", "test_same_job_again_is_cached"}


def test_failure_messages_name_figure_limit_and_window(sim_suite):
    cases = _cases(sim_suite[1])
    tracking = _failure(cases["test_tight_tracking_fails_naming_figure_limit_window"])
    assert "max |q1 - q1_ref| over the last 0.5 s (1-1.5 s) is " in tracking
    assert "> q1_tol 1e-12 m" in tracking
    chatter = _failure(cases["test_first_order_smc_chatters_beyond_the_bound"])
    assert "max |s1| after 1 s is " in chatter
    assert "> 4 (F + G2 V_M) tau^2 = " in chatter and "suboptimal.V_M1 60, tau 0.001 s" in chatter
    deadlines = _failure(cases["test_deadlines_of_a_run_without_them_fail"])
    assert "a simulate run has no deadlines to judge" in deadlines
    # pytest rewrote smc_hil.acceptance's asserts (registered by the plugin): the failing
    # expression is introspected below the message
    assert "E       assert not ['max |s1| after 1 s is " in sim_suite[0].stdout


def test_a_user_error_fails_the_test_with_its_one_line(sim_suite):
    case = _cases(sim_suite[1])["test_user_error_is_one_line"]
    message = _failure(case).removeprefix("Failed: ")   # pytest.fail's own prefix
    assert message == ("smc-hil: --set: suboptimal.V_M1: value 'fast' is not a float "
                       "(allowed: float > 0.0 [N/s])")
    assert "\n" not in message and "Traceback" not in message


def test_key_figures_are_junit_properties_and_the_run_is_cached(sim_suite):
    _, junit, out = sim_suite
    cases = _cases(junit)
    first = _properties(cases["test_nominal_meets_the_papers_criteria"])
    again = _properties(cases["test_same_job_again_is_cached"])
    assert first["exit_code"] == "0" and first["converged"] == "True"
    assert float(first["max_abs_q1_err_last_window"]) < 1e-4
    assert float(first["max_abs_lambda_err_last_window"]) < 0.1
    assert again["run"] == first["run"]  # one folder for the same job asked twice
    folders = sorted(p.name for p in out.iterdir())
    assert len(folders) == 2, folders  # nominal and smc1; the user error wrote nothing
    failed = _properties(cases["test_first_order_smc_chatters_beyond_the_bound"])
    assert failed["exit_code"] == "6" and failed["reason"].startswith("smc-hil: simulate: ")
    assert Path(failed["report"]).is_file()  # --hil-report=failed: the failed test's report


def test_pytests_testcase_properties_break_the_jenkins_schema_and_smc_hil_moves_them(
        sim_suite, tmp_path):
    native = sim_suite[1]
    ok, error = _valid(native)
    assert not ok and "properties" in error  # pytest documents this for record_property
    strict = tmp_path / "strict.xml"
    strict.write_bytes(native.read_bytes())
    to_suite_properties(strict)
    assert _valid(strict) == (True, "None")
    xml = junitparser.JUnitXml.fromfile(str(strict))
    suite = next(iter(xml))
    props = {p.name: p.value for p in suite.properties()}
    assert props["test_inner_sim::test_nominal_meets_the_papers_criteria::exit_code"] == "0"
    assert len(_cases(strict)) == 6


def test_absent_bus_skips_with_the_reason(pytester):
    pytester.makepyfile(test_inner_bus=ABSENT_BUS_SUITE)
    result = pytester.runpytest("--hil-bus", "socketcan:vcan9", "-rs")
    result.assert_outcomes(skipped=1)
    result.stdout.fnmatch_lines(["*bus absent: socketcan*vcan9*"]
                                if hasattr(__import__("socket"), "AF_CAN") else
                                ["*bus absent: socketcan: this Python/kernel has no AF_CAN*"])


def test_a_bad_bus_option_is_a_usage_error(pytester):
    pytester.makepyfile(test_inner_bus=ABSENT_BUS_SUITE)
    result = pytester.runpytest("--hil-bus", "carrier-pigeon:1")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["*--hil-bus: value 'carrier-pigeon:1': unknown transport*"])


def test_smc_hil_test_runs_the_shipped_suite_with_junit_and_html(tmp_path):
    junit, html = tmp_path / "acceptance.xml", tmp_path / "acceptance.html"
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "test", "--junit", str(junit),
                           "--html", str(html), "-k", "one_dof", "--hil-out",
                           str(tmp_path / "runs"), "--", "-q"],
                          check=False, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert _valid(junit) == (True, "None")
    cases = _cases(junit)
    assert list(cases) == ["test_one_dof_drive_converges_with_at_most_one_trapping_point"]
    props = {p.name: p.value for p in next(iter(junitparser.JUnitXml.fromfile(str(junit))))
             .properties()}
    key = ("hil_configs.acceptance.test_acceptance_paper::"
           "test_one_dof_drive_converges_with_at_most_one_trapping_point")
    assert props[f"{key}::exit_code"] == "0" and props[f"{key}::converged"] == "True"
    assert "pytest-html" in html.read_text()


def test_smc_hil_test_exit_status_is_pytests(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "test", "-k", "no_such_test"],
                          check=False, capture_output=True, text=True, timeout=300)
    assert proc.returncode == pytest.ExitCode.NO_TESTS_COLLECTED, proc.stdout[-2000:]


def test_two_xdist_workers_run_the_same_hil_job_without_clashing(pytester, tmp_path):
    pytester.makepyfile(test_inner_xdist=XDIST_SUITE)
    out, junit = tmp_path / "runs", tmp_path / "junit.xml"
    result = pytester.runpytest_subprocess("-n", "2", "--dist", "each", f"--hil-out={out}",
                                           f"--junitxml={junit}", "-p", "no:cacheprovider",
                                           timeout=900)
    result.assert_outcomes(failed=2)  # assert_converged, on each worker, after the checks
    messages = [_failure(c) for c in _cases_list(junit)]
    assert len(messages) == 2
    for message in messages:  # the run's one-line reason, not a traceback of the run
        assert "did not converge: run: 0.3 s long, shorter than goals.window_s 0.5 s" \
            in message, message
        assert "[exit 6: smc-hil: hil: did not converge: " in message  # the job's own line
    runs = sorted(p for p in out.glob("gw*/hil-*") if p.is_dir())
    assert [p.parent.name for p in runs] == ["gw0", "gw1"]
    buses = {tomllib.loads((p / "run.toml").read_text())["bus"]["channel"] for p in runs}
    assert len(buses) == 2  # each worker's hil made its own embedded bus


# -- the runner's command lines (no job started) -----------------------------------------------
def test_hil_runs_get_the_options_config_and_bus_before_their_own_sets(tmp_path):
    runner = Runner("hil", tmp_path, config="hil_configs/vcan.toml",
                    bus_sets=tuple(parse_bus("socketcan:vcan1")))
    assert runner.argv(set={"suboptimal.V_M1": 80, "surfaces.decoupling": False},
                       duration=1.5) == [
        "hil", "--config", "hil_configs/vcan.toml", "--set", "bus.transport=socketcan",
        "--set", "bus.channel=vcan1", "--set", "suboptimal.V_M1=80",
        "--set", "surfaces.decoupling=false", "--duration", "1.5"]
    assert runner.argv(config="hil_configs/realtime.toml")[:3] == [
        "hil", "--config", "hil_configs/realtime.toml"]   # a test's own config wins


def test_simulate_runs_ignore_the_bus_and_need_a_scenario(tmp_path):
    runner = Runner("simulate", tmp_path, bus_sets=("bus.transport=socketcan",))
    assert runner.argv(scenario="cartesian", controller="smc1", rate=1000, duration=1.5) == [
        "simulate", "--scenario", "cartesian", "--no-progress", "--controller", "smc1",
        "--rate", "1000", "--duration", "1.5"]
    with pytest.raises(RunError, match="sim.run: scenario= is required"):
        runner.run(duration=1.0)


@pytest.mark.parametrize(("spec", "sets"), [
    ("embedded", ["bus.transport=embedded"]),
    ("socketcan:can0", ["bus.transport=socketcan", "bus.channel=can0"]),
    ("pcan:PCAN_USBBUS1", ["bus.transport=pcan", "bus.channel=PCAN_USBBUS1"]),
])
def test_bus_specs(spec, sets):
    assert parse_bus(spec) == sets
