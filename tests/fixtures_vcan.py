"""Fixtures for tests that need a real SocketCAN ``vcan0``.

Mark such a test ``@pytest.mark.vcan`` and take the ``vcan_channel`` fixture (the interface
name, ``"vcan0"``). Where the running kernel has no usable vcan (this project's build machines
and CI), those tests are skipped on the host and run instead inside a QEMU VM with a Debian
kernel by ``tests/system/test_vcan_in_vm.py``, which fails if any of them fails there.
"""

from __future__ import annotations

import functools
import os
import shutil
import socket
import subprocess

import pytest

__all__ = ["VCAN_IFACE", "VM_SKIP_REASON", "host_has_vcan", "vcan_channel", "vcan_marker_gate"]

VCAN_IFACE = "vcan0"
VM_SKIP_REASON = "runs inside the QEMU VM (tests/system/test_vcan_in_vm.py)"

#: ``modprobe`` / ``ip link`` must answer quickly on a healthy host [s].
_SETUP_TIMEOUT_S = 20.0


def _can_bind(iface: str) -> bool:
    """True if a raw CAN socket can be bound to ``iface`` (kernel CAN support + interface up)."""
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((iface,))
        return True
    except (OSError, AttributeError):
        return False


def _try_create(iface: str) -> None:
    """As root, load the vcan module and create ``iface`` (best effort, errors ignored)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return
    commands = [["modprobe", "vcan"], ["ip", "link", "add", "dev", iface, "type", "vcan"],
                ["ip", "link", "set", "up", iface]]
    for cmd in commands:
        try:
            subprocess.run(cmd, capture_output=True, timeout=_SETUP_TIMEOUT_S, check=False)
        except (OSError, subprocess.TimeoutExpired):
            return


@functools.cache
def host_has_vcan(iface: str = VCAN_IFACE) -> bool:
    """True if the running kernel has a usable ``iface``, creating it first when root can.

    Cached: probed once per test session.
    """
    if not hasattr(socket, "AF_CAN"):
        return False
    if _can_bind(iface):
        return True
    _try_create(iface)
    return _can_bind(iface)


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """The SocketCAN interface name for python-can (``"vcan0"``); skips without vcan."""
    if not host_has_vcan():
        pytest.skip(VM_SKIP_REASON)
    return VCAN_IFACE


@pytest.fixture(autouse=True)
def vcan_marker_gate(request: pytest.FixtureRequest) -> None:
    """Skip tests marked ``vcan`` on a host without vcan, even if they never ask for the channel."""
    if request.node.get_closest_marker("vcan") is not None and not host_has_vcan():
        pytest.skip(VM_SKIP_REASON)
