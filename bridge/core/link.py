"""Moved from bridge.protocols.smc_dbc.link (issue 16 layout)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class Cycle:
    """One measurement: cycle index ``k``, sample time ``t_s`` = k / rate [s], values by name,
    and the monotonic receive time ``received_ns`` [ns] (time.perf_counter_ns)."""

    k: int
    t_s: float
    meas: dict[str, float]
    received_ns: int = 0


class PlantFinished(Exception):
    """The plant side ended the run (raised by :meth:`PlantLink.wait_cycle`)."""


class PlantLink(Protocol):
    """What the controller process needs from the plant side."""

    def open(self) -> None:
        """Connect (bus, drives); raise a UserError/TransportError if impossible."""

    def wait_cycle(self, timeout_s: float) -> Cycle | None:
        """The next complete measurement, None after ``timeout_s`` [s]; PlantFinished at the end."""

    def send_command(self, k: int, cmd: Mapping[str, float]) -> None:
        """Command u_k [N] answering cycle ``k``."""

    def report(self, state: str, k: int) -> None:
        """Tell the plant side the controller's life-cycle state (RUNNING, HOLD, FINISHED)."""

    def safe_stop(self, reason: str) -> None:
        """Stop commanding (measurements lost or shutdown); the plant side goes safe."""

    def stats(self) -> dict:
        """Counters for metrics.json: frames rejected by reason, clamps, plant states seen."""

    def close(self) -> None:
        """Release the bus (idempotent)."""

    #: Why the link stopped the run by itself (safety limit, drive fault, ...); None: it did not.
    stop_reason: str | None
