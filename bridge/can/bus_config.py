"""``[bus]`` of a checked HIL config as a typed, frozen value (issue 16 item 2).

The schema (keys, ranges, what each means) is ``bridge.config.hil_config.SCHEMA["bus"]``; this
module is the CAN room's view of it, so that the transports read attributes rather than string
lookups. It lives here, below ``bridge.config``, because the transports (this room) consume it.
The defaults below are the ones the schema's docs state for optional keys ("absent: ...").
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from smc_hil import CONFIG_DIR

#: The embedded server's host unless ``bus.allow_non_loopback`` (bridge/can/transport.py LOOPBACK).
LOOPBACK = "127.0.0.1"
#: ``bus.embedded_server`` when the key is absent: the WebSocket hub (bridge/can/can_hub.py).
DEFAULT_EMBEDDED_SERVER = "hub"


@dataclass(frozen=True)
class BusConfig:
    """The bus of a run: transport, channel, protocol and bit rates [bit/s].

    ``embedded_server`` is None when the key is absent (the hub serves: see
    :attr:`server_kind`), so that a table written back stays the one the user wrote.
    ``send_timeout_s`` [s], ``remote_port`` (0: none), ``emulate_timing`` and
    ``allow_non_loopback`` carry the schema's documented defaults. The defaults of the other
    fields (hil_configs/default.toml's values) serve a bus built in code (tests, benchmarks:
    ``BusConfig("virtual", "ch")``); a checked table has every key (:meth:`from_table`).
    """

    transport: str
    channel: str = ""
    protocol: str = "smc-dbc"
    host: str = LOOPBACK
    port: int = 0
    bitrate: int = 1_000_000
    data_bitrate: int = 2_000_000
    fd: bool = False
    dbc: str = "smc_hil.dbc"
    embedded_server: str | None = None
    allow_non_loopback: bool = False
    emulate_timing: bool = False
    remote_port: int = 0
    send_timeout_s: float = 0.0

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> BusConfig:
        """From a checked ``[bus]`` table (every required key present)."""
        return cls(protocol=t["protocol"], transport=t["transport"], channel=t["channel"],
                   host=t["host"], port=int(t["port"]), bitrate=int(t["bitrate"]),
                   data_bitrate=int(t["data_bitrate"]), fd=bool(t["fd"]), dbc=t["dbc"],
                   embedded_server=t.get("embedded_server"),
                   allow_non_loopback=bool(t.get("allow_non_loopback", False)),
                   emulate_timing=bool(t.get("emulate_timing", False)),
                   remote_port=int(t.get("remote_port", 0)),
                   send_timeout_s=float(t.get("send_timeout_s", 0.0)))

    @property
    def server_kind(self) -> str:
        """The embedded transport's server: ``unix``, ``hub`` (also when absent) or ``can-remote``."""
        return self.embedded_server or DEFAULT_EMBEDDED_SERVER

    @property
    def dbc_path(self) -> str:
        """The DBC file, resolved under hil_configs/ (``bus.dbc`` is relative to it)."""
        return str(CONFIG_DIR / self.dbc)

    def joined(self, port: int, channel: str) -> BusConfig:
        """The same bus once its server is up: the port and channel ``hil`` picked."""
        return replace(self, port=port, channel=channel)
