"""A canopen ``Network`` over an already opened python-can bus (any transport of the bridge).

Periodic frames (heartbeat) are sent by python-can's thread-based cyclic task on every
transport: python-can-remote's own ``send_periodic`` fails ("super() argument 1 must be a type"),
and one mechanism everywhere keeps the timing behaviour the same on vcan and the embedded bus.
"""

from __future__ import annotations

import can
import canopen
from can.broadcastmanager import ThreadBasedCyclicSendTask
from canopen.network import PeriodicMessageTask

from bridge.can.transport import shutdown_quietly


class _ThreadedTask(PeriodicMessageTask):
    def __init__(self, can_id: int, data: bytes, period: float, bus, lock, remote: bool = False):
        self._lock = lock
        super().__init__(can_id, data, period, bus, remote)

    def _start(self) -> None:
        self._task = ThreadBasedCyclicSendTask(self.bus, self._lock, self.msg, self.period)


class Network(canopen.Network):
    """canopen's Network with thread-based periodic transmission (see module doc); the tasks
    are remembered so that :func:`close_network` stops them before the bus goes."""

    def send_periodic(self, can_id: int, data: bytes, period: float,
                      remote: bool = False) -> PeriodicMessageTask:
        task = _ThreadedTask(can_id, data, period, self.bus, self.send_lock, remote)
        self.__dict__.setdefault("periodic_tasks", []).append(task)
        return task


def open_network(bus: can.BusABC, notifier: bool = True) -> Network:
    """Attach canopen to ``bus``: one notifier thread dispatches frames to the nodes, or none
    (``notifier=False``: the caller's loop reads the bus and feeds ``network.notify``)."""
    network = Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.1) if notifier else None
    return network


def close_network(network: canopen.Network) -> None:
    """Stop periodic tasks, the notifier, and shut the bus down (idempotent)."""
    for node in list(network.values()):
        nmt = getattr(node, "nmt", None)
        if hasattr(nmt, "stop_heartbeat"):
            nmt.stop_heartbeat()
    for task in network.__dict__.pop("periodic_tasks", []):
        task.stop()
    if network.notifier is not None:
        network.notifier.stop()
        network.notifier = None
    if network.bus is not None:
        shutdown_quietly(network.bus)  # the embedded server may be gone
        network.bus = None
