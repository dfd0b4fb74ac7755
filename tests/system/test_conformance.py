"""``smc-hil conformance`` (issue 20, item 6) against the project's own controller and plant (every
check passes) and against deliberately broken plants (tests/independent_node.py --broken): the
broken rule fails, the exit status is 1 and the JUnit file says which."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from test_independent_node import NODE, REPO, SCENARIO, SMC, _initial, bus  # noqa: F401 (fixture)

from fmu_src.build import ensure_fmu

FAST = ["--set", "timing.lockstep_timeout_s=0.3"]
#: the node is started right after the check: seconds are plenty (a broken one costs them all)
ANNOUNCE = ["--announce-timeout", "5"]


def _conformance(role: str, channel: str, junit: Path, *node_cmd: str) -> tuple[int, str, dict]:
    """Start the conformance check, then the node under test; the check's status, output and
    JUnit verdicts by check name (True: passed)."""
    check = subprocess.Popen([*SMC, "conformance", "--role", role, "--bus", f"unix:{channel}",
                              *FAST, *ANNOUNCE, "--junit", str(junit)], cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    node = subprocess.Popen(list(node_cmd), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    out, err = check.communicate(timeout=600)
    node.communicate(timeout=600)
    cases = ET.parse(junit).getroot().findall("testcase") if junit.exists() else []
    return check.returncode, out + err, {c.get("name"): c.find("failure") is None for c in cases}


def _name(verdicts: dict, start: str) -> str:
    return next(n for n in verdicts if n.startswith(start))


def test_the_projects_controller_passes_every_check(tmp_path, bus):
    status, out, verdicts = _conformance(
        "controller", bus, tmp_path / "c.xml", *SMC, "controller", "--set", f"bus.channel={bus}",
        *FAST, "--duration", "1", "--out", str(tmp_path / "c"))
    assert status == 0, out
    assert len(verdicts) == 7 and all(verdicts.values()), out


def test_the_projects_plant_passes_every_check(tmp_path, bus):
    status, out, verdicts = _conformance(
        "plant", bus, tmp_path / "p.xml", *SMC, "plant", "--set", f"bus.channel={bus}", *FAST,
        "--duration", "0.1", "--out", str(tmp_path / "p"))
    assert status == 0, out
    assert len(verdicts) == 8 and all(verdicts.values()), out


def _broken_node(tmp_path: Path, channel: str, *broken: str, duration_s: float = 0.1) -> list[str]:
    return [*NODE, "--channel", channel, "--fmu", str(ensure_fmu("ConstrainedRobot", "2.0")),
            "--scenario", str(SCENARIO), "--initial", _initial(), "--duration", str(duration_s),
            "--timeout", "0.3", "--rows", str(tmp_path / "node.csv"), "--broken", *broken]


def test_a_plant_with_a_wrong_echo_fails_the_echo_check(tmp_path, bus):
    status, out, verdicts = _conformance("plant", bus, tmp_path / "e.xml",
                                         *_broken_node(tmp_path, bus, "echo"))
    assert status == 1, out
    assert not verdicts[_name(verdicts, "echo names")], out
    assert verdicts[_name(verdicts, "handshake")] and verdicts[_name(verdicts, "length and CRC")]
    # the node from the spec has no command watchdog: that rule fails too, and says so
    assert not verdicts[_name(verdicts, "command watchdog")]
    assert "FAIL  echo names" in out


def test_a_plant_that_starts_without_ready_fails_the_handshake(tmp_path, bus):
    status, out, verdicts = _conformance("plant", bus, tmp_path / "h.xml",
                                         *_broken_node(tmp_path, bus, "handshake", duration_s=0.02))
    # (20 cycles: the check fails at the handshake; each unanswered cycle costs the node --timeout)
    assert status == 1, out
    assert not verdicts[_name(verdicts, "handshake")], out


def test_a_wrong_bus_spec_is_one_line_exit_2():
    proc = subprocess.run([*SMC, "conformance", "--role", "plant", "--bus", "can0"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--bus" in proc.stderr


def test_a_broken_controller_fails_the_counter_and_fault_checks(tmp_path, bus):
    broken = [sys.executable, str(REPO / "tests" / "broken_controller.py"), bus, "30"]
    status, out, verdicts = _conformance("controller", bus, tmp_path / "b.xml", *broken)
    assert status == 1, out
    assert verdicts[_name(verdicts, "handshake")], out
    assert not verdicts[_name(verdicts, "one command per measurement")], out
    assert not verdicts[_name(verdicts, "no answer to a corrupted")], out  # it checks no CRC
