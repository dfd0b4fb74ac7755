"""The shipped configurations as package data: HIL configs (``*.toml``), the DBC, ``scenarios/``,
``examples/`` and ``sweeps/``. Found through :func:`smc_hil.paths.config_dir`; no code here."""
