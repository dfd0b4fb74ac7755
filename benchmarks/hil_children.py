"""The child processes of a running ``smc-hil hil``, by role (for the benchmarks' RSS and CPU
samples): a role is named by marks, one of which must be a whole argument of its command line."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path


def children(pid: int, roles: Mapping[str, tuple[bytes, ...]]) -> dict[str, int]:
    """{role: pid} of the processes whose parent is ``pid`` and whose argv holds a mark of
    the role (e.g. ``{"plant": (b"plant",)}``)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:  # it ended meanwhile
            continue
        if ppid == pid:
            found.update({role: int(entry.name) for role, marks in roles.items()
                          if any(mark in argv for mark in marks)})
    return found


def status_mib(pid: int, field: str) -> float | None:
    """A kB field of ``/proc/<pid>/status`` (``VmRSS``, ``VmHWM``, ...) [MiB]; None once the
    process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None
