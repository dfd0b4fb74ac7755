"""The vcan-marked tests, run for real inside a QEMU VM when this kernel has no SocketCAN.

On a host with vcan the marked tests run directly and this test is skipped. Without vcan it
boots a Debian kernel with virtme-ng (TCG, no KVM), runs ``pytest -m vcan`` inside and fails if
the inner run collected nothing, or anything failed. If the VM cannot be started it fails under
CI (env ``CI`` set) and is skipped elsewhere with the packages to install.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from fixtures_vcan import VM_SKIP_REASON, host_has_vcan
from vm import launcher

pytestmark = pytest.mark.slow


def _vm_unavailable(reason: str) -> None:
    if os.environ.get("CI", "").lower() not in ("", "0", "false", "no"):
        pytest.fail(f"CI must run the vcan tests but the VM cannot start: {reason}")
    pytest.skip(f"vcan tests need the QEMU VM: {reason} ({launcher.INSTALL_HINT})")


def test_vcan_tests_pass_inside_vm(tmp_path, capsys) -> None:
    if os.environ.get("SMC_HIL_IN_VM") == "1":
        pytest.skip("already inside the VM")
    if host_has_vcan():
        pytest.skip("this kernel has vcan: the vcan tests ran directly")
    try:
        result = launcher.run_in_vm(tmp_path / "vm")
    except launcher.VmUnavailable as exc:
        _vm_unavailable(str(exc))
    with capsys.disabled():  # show the inner results in the CI log even when this test passes
        print("\n--- vcan tests inside the QEMU VM ---\n" + result.summary())
    tail = result.log[-4000:]
    assert result.exit_status is not None, f"the guest never finished pytest; see {tmp_path}/vm"
    counts = result.counts()
    assert counts.get("passed", 0) >= 1, f"inner pytest ran no test:\n{tail}"
    assert counts.get("failed", 0) == counts.get("error", 0) == 0, f"inner failures:\n{tail}"
    assert VM_SKIP_REASON not in result.log, f"vcan0 was not usable inside the VM:\n{tail}"
    assert result.exit_status == 0, f"inner pytest exited {result.exit_status}:\n{tail}"


# ------------------------------------------------ the harness itself (no VM needed, fast)

JUNIT = """<?xml version="1.0" encoding="utf-8"?><testsuites><testsuite name="pytest">
<testcase classname="tests.test_a" name="test_ok" time="1.5"/>
<testcase classname="tests.test_a" name="test_bad" time="0.1"><failure message="x"/></testcase>
<testcase classname="tests.test_b.TestC" name="test_skip" time="0"><skipped message="s"/></testcase>
<testcase classname="tests.test_b" name="test_err" time="0"><error message="e"/></testcase>
</testsuite></testsuites>"""


def test_junit_outcomes_and_durations(tmp_path) -> None:
    path = tmp_path / "j.xml"
    path.write_text(JUNIT)
    outcomes, durations = launcher.parse_junit(path)
    assert outcomes == {"tests.test_a::test_ok": "passed", "tests.test_a::test_bad": "failed",
                        "tests.test_b.TestC::test_skip": "skipped", "tests.test_b::test_err": "error"}
    assert durations["tests.test_a::test_ok"] == 1.5


def test_results_without_guest_files_mean_the_guest_never_finished(tmp_path) -> None:
    result = launcher._read_results(tmp_path, 0.0, 3.0)
    assert result.exit_status is None and result.outcomes == {} and result.total_s == 3.0


def test_kernel_choice_needs_vcan_module(tmp_path, monkeypatch) -> None:
    boot = tmp_path / "boot"
    boot.mkdir()
    (boot / "vmlinuz-6.1.0-9-amd64").touch()
    with pytest.raises(launcher.VmUnavailable, match="linux-image-amd64"):
        launcher.find_kernel(boot)  # no /lib/modules/6.1.0-9-amd64/.../vcan.ko


def test_guest_script_creates_vcan_and_runs_only_vcan_tests(tmp_path) -> None:
    files = launcher.vcan_test_files()
    assert launcher.REPO / "tests" / "system" / "test_vcan_smoke.py" in files
    assert launcher.REPO / "tests" / "system" / "test_vcan_in_vm.py" not in files  # no recursion
    script = launcher.guest_script(tmp_path, files, [])
    assert launcher.GUEST_SETUP in script and "SMC_HIL_IN_VM=1" in script
    assert "-m vcan" in script and str(tmp_path / "vcan.xml") in script


def test_guest_script_runs_a_command_in_the_checkout_with_vcan(tmp_path) -> None:
    script = launcher.command_script(tmp_path, ["python", "bench it.py", "--inside"])
    assert launcher.GUEST_SETUP in script and "SMC_HIL_IN_VM=1" in script
    assert "'bench it.py'" in script and "-m vcan" not in script  # quoted, and no pytest
    assert f"cd {launcher.REPO} " in script and f"OUT={tmp_path}\n" in script.replace(";", "\n")
    assert 'echo $? > "$OUT/inner.rc"' in script  # the command's exit status, read by the host


def test_results_dir_under_guest_tmpfs_is_shared(tmp_path) -> None:
    assert launcher._shared_dirs(Path("/tmp/x"), Path("/work/repo")) == ["--rwdir=/tmp/x"]


@pytest.mark.parametrize("ci,expected", [("true", pytest.fail.Exception), ("", pytest.skip.Exception)])
def test_missing_vm_fails_under_ci_and_skips_elsewhere(monkeypatch, ci, expected) -> None:
    monkeypatch.setenv("CI", ci)
    with pytest.raises(expected, match="no qemu"):
        _vm_unavailable("no qemu")
