"""The vcan-marked tests, run for real inside a QEMU VM when this kernel has no SocketCAN.

On a host with vcan the marked tests run directly and this test is skipped. Without vcan it
boots a Debian kernel with virtme-ng (TCG, no KVM), runs ``pytest -m vcan`` inside and fails if
the inner run collected nothing, or anything failed. If the VM cannot be started it fails under
CI (env ``CI`` set) and is skipped elsewhere with the packages to install.
"""

from __future__ import annotations

import os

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
