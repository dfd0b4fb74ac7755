"""``smc-hil bus --config FILE``: the embedded CAN bus alone, until Ctrl-C.

``smc-hil hil`` starts the embedded bus for its own run; this starts the same bus
(:meth:`bridge.can.transport.EmbeddedServer.for_bus`: the unix bus's directory, or the hub) and
prints how to join it -- the ``--set`` items that make ``smc-hil plant``, ``controller`` and
``monitor`` use it with the same config, and the python-can arguments of a foreign client -- so
the processes of a run can be started by hand, or a node written from docs/protocol.md can face
``smc-hil controller``. It stops on SIGINT/SIGTERM (exit 0) and says so; if the bus's own
process dies meanwhile it exits 1.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from bridge.can.bus_config import BusConfig
from bridge.can.transport import EmbeddedServer
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from smc_hil.errors import ConfigError

#: How often the bus's helper process is checked for life while waiting [s].
POLL_S = 0.5

EPILOG = """\
examples:
  smc-hil bus                                     # default.toml: the unix bus in a new 0700 directory
  smc-hil bus --set bus.channel=/tmp/mybus         # the unix bus at a directory you choose
  smc-hil bus --set bus.embedded_server=hub        # the WebSocket hub (python-can remote clients)
  smc-hil bus --set bus.remote_port=8765           # unix bus + python-can-remote server for foreign clients
then, in other shells, with the --set line it prints:
  smc-hil controller --set bus.channel=DIR --out runs/c
  smc-hil plant --set bus.channel=DIR --out runs/p
  smc-hil monitor --set bus.channel=DIR
Only bus.transport = "embedded" is started here (a socketcan or hardware bus exists without it).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="HIL config (default hil_configs/default.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value (repeatable), e.g. bus.channel=/tmp/bus")
    parser.add_argument("--log", type=Path, default=None, metavar="FILE",
                        help="the bus's own log (default: discarded)")


def join_sets(bus: BusConfig, server) -> list[str]:
    """The ``--set`` items that make a process of the same config join ``server``'s bus."""
    if bus.embedded_server == "unix":
        return [f"bus.channel={server.channel}"]
    return [f"bus.port={server.port}"]


def foreign_clients(bus: BusConfig, server) -> list[str]:
    """python-can calls that join the bus from any program (``can.Bus(...)``)."""
    if bus.embedded_server == "unix":
        lines = [f'can.Bus(interface="unix_dgram", channel="{server.channel}")']
        if getattr(server, "remote", None) is not None:
            lines.append(f'can.Bus(interface="remote", channel="{server.remote.url}")')
        return lines
    return [f'can.Bus(interface="remote", channel="{server.url}")']


def instructions(cfg: RunConfig | dict, server) -> str:
    """What ``smc-hil bus`` prints once the bus is up."""
    run = RunConfig.of(cfg)
    sets = " ".join(f"--set {s}" for s in join_sets(run.bus, server))
    config = "" if run.source.endswith("default.toml") else f" --config {run.source}"
    kind = run.bus.server_kind
    lines = [f"smc-hil: bus: embedded bus ({kind}) up; Ctrl-C stops it",
             f"join with: {sets}",
             f"  smc-hil controller{config} {sets} --out runs/c",
             f"  smc-hil plant{config} {sets} --out runs/p",
             f"  smc-hil monitor{config} {sets}",
             "foreign python-can clients:"]
    lines += [f"  {c}" for c in foreign_clients(run.bus, server)]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:

    run = RunConfig.of(load_hil_config(args.config, args.set))
    if run.transport != "embedded":
        raise ConfigError(run.source, "bus.transport",
                          f"value {run.transport!r}: there is nothing to start",
                          '"embedded" (a socketcan or hardware bus exists without smc-hil)')
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    server = EmbeddedServer.for_bus(run.bus, args.log)
    try:
        server.start()
        print(instructions(run, server), flush=True)
        while not stop.wait(POLL_S):
            if server.proc is not None and server.proc.poll() is not None:
                print(f"smc-hil: bus: the bus's process exited with {server.proc.returncode}",
                      file=sys.stderr)
                return 1
        print("smc-hil: bus: stopped", file=sys.stderr)
        return 0
    finally:
        server.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
