"""Fixtures of the CAN bridge tests: a leak check (no open transport, no child process left
behind), the default codec, and transport configs for the contract suite."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

from bridge.codec import Codec
from bridge.transport import OPEN_TRANSPORTS, EmbeddedServer

__all__ = ["bridge_leak_check", "codec", "embedded_server", "child_pids", "virtual_bus_cfg"]

_channel_ids = itertools.count()


def child_pids() -> set[int]:
    """PIDs of live (non-zombie) child processes of this test process (from /proc)."""
    me, found = os.getpid(), set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rpartition(")")[2].split()
        if int(fields[1]) == me and fields[0] != "Z":
            found.add(int(entry.name))
    return found


@pytest.fixture
def bridge_leak_check():
    """Fail the test if it leaves an open transport or a child process behind."""
    before = child_pids()
    yield
    leaked = [f"{t.kind}:{t.channel}" for t in list(OPEN_TRANSPORTS)]
    for t in list(OPEN_TRANSPORTS):
        t.close()
    assert not leaked, f"test left transports open: {leaked}"
    assert child_pids() <= before, f"test left child processes: {child_pids() - before}"


@pytest.fixture
def codec() -> Codec:
    """A fresh codec on the default DBC (fresh counters and E2E state)."""
    return Codec()


@pytest.fixture
def virtual_bus_cfg() -> dict:
    """A ``[bus]`` table for a fresh in-process virtual channel."""
    return {"transport": "virtual", "channel": f"test{next(_channel_ids)}", "fd": False,
            "host": "127.0.0.1", "port": 0}


@pytest.fixture(scope="module")
def embedded_server():
    """One python-can-remote server per test module (started as a child process)."""
    with EmbeddedServer() as server:
        yield server
