"""The smc-dbc protocol (hil_configs/smc_hil.dbc, docs/protocol.md)."""
