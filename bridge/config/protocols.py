"""Protocol plugins by ``bus.protocol``: the one table that names them.

As python-can's interface table does, the table maps a name to "module:attribute" strings and
imports a part only when asked, so the layers below the plugins (config, CAN, core) never import
a protocol, and a third protocol is one new package under ``bridge/protocols/`` plus one entry
here. Each protocol package provides:

- ``link`` -- the controller side: a :class:`bridge.core.link.PlantLink` class built as
  ``Class(run, measurement_names, command_names)`` (``run``: the typed RunConfig);
- ``plant_process`` -- the module of the plant-side process ``hil`` starts (a subcommand
  module: ``add_arguments(parser)``, ``run(args)``);
- ``run_view`` -- ``hil``'s view of the protocol (progress counter, the merge of result.csv,
  metrics keys): ``Class(cfg)``;
- ``decoder`` -- the monitor's and report's decoder of its frames: ``Class(cfg, scenario)``;
- ``schema`` / ``validate`` (optional) -- config tables it adds to the HIL schema and its
  cross-table check ``validate(cfg, source)``;
- ``settings`` (optional) -- ``settings(cfg)``: the typed, frozen view of its tables, which
  :class:`bridge.config.run_config.RunConfig` carries, opaque, as ``protocol_settings``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ProtocolEntry:
    """Where each part of one protocol lives ("module:attribute"; plant_process: a module)."""

    link: str
    plant_process: str
    run_view: str
    decoder: str
    schema: str | None = None
    validate: str | None = None
    settings: str | None = None


PROTOCOLS: dict[str, ProtocolEntry] = {
    "smc-dbc": ProtocolEntry(
        link="bridge.protocols.smc_dbc.link:DbcPlantLink",
        plant_process="bridge.protocols.smc_dbc.plant_process",
        run_view="bridge.protocols.smc_dbc.run_view:DbcRunView",
        decoder="bridge.protocols.smc_dbc.decoder:DbcDecoder"),
    "cia402": ProtocolEntry(
        link="bridge.protocols.cia402.link:Cia402PlantLink",
        plant_process="bridge.protocols.cia402.sim_process",
        run_view="bridge.protocols.cia402.run_view:Cia402RunView",
        decoder="bridge.protocols.cia402.decoder:Cia402Decoder",
        schema="bridge.protocols.cia402.schema:SECTIONS",
        validate="bridge.protocols.cia402.schema:validate",
        settings="bridge.protocols.cia402.schema:settings"),
}


def load(ref: str) -> Any:
    """The attribute a "module:attribute" string names (a bare module: the module)."""
    module, _, attr = ref.partition(":")
    mod = importlib.import_module(module)
    return getattr(mod, attr) if attr else mod


def part(protocol: str, name: str) -> Any:
    """Part ``name`` (link, run_view, decoder, ...) of ``protocol``, imported."""
    return load(getattr(PROTOCOLS[protocol], name))


def schema_tables() -> dict:
    """Every protocol's config tables, merged (added to the HIL config's schema)."""
    tables: dict = {}
    for entry in PROTOCOLS.values():
        if entry.schema:
            tables.update(load(entry.schema))
    return tables


def validate_all(cfg: dict, source: str) -> None:
    """Each protocol's cross-table check of a checked config (raises ConfigError)."""
    for entry in PROTOCOLS.values():
        if entry.validate:
            load(entry.validate)(cfg, source)


def protocol_settings(cfg: Mapping[str, Any]) -> Any:
    """The typed settings of ``bus.protocol`` from a checked config (None: it has none)."""
    entry = PROTOCOLS[cfg["bus"]["protocol"]]
    return load(entry.settings)(cfg) if entry.settings else None


def make_plant_link(run: Any, measurement_names: Sequence[str],
                    command_names: Sequence[str]) -> Any:
    """The controller-side link of ``run.protocol`` (``run``: a
    :class:`bridge.config.run_config.RunConfig`), constructed (not yet opened)."""
    return part(run.protocol, "link")(run, measurement_names, command_names)
