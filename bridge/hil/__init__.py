"""the HIL run: cycle engine, plant and controller processes, plant links, configs, outcome."""
