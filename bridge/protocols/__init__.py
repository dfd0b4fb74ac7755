"""Bus protocols as plugins, one package each (smc_dbc, cia402): its controller-side link, its plant
side, its decoder for the monitor and report, its schema; looked up by name in
bridge.config.hil_config.PROTOCOLS."""
