"""A canopen ``Network`` over an already opened python-can bus (any transport of the bridge)."""

from __future__ import annotations

import can
import canopen


def open_network(bus: can.BusABC) -> canopen.Network:
    """Attach canopen to ``bus``: one notifier thread dispatches frames to the nodes."""
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.1)
    return network


def close_network(network: canopen.Network) -> None:
    """Stop the notifier and shut the bus down (idempotent)."""
    if network.notifier is not None:
        network.notifier.stop()
        network.notifier = None
    if network.bus is not None:
        network.bus.shutdown()
        network.bus = None
