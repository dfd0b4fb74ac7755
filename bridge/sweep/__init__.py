"""Robustness sweeps: thousands of closed-loop runs on Dask distributed (``smc-hil sweep``).

``spec`` parses and checks a sweep spec (``hil_configs/sweeps/*.toml``) into runs, ``runner``
executes a batch of runs inside one worker process, ``engine`` drives a Dask cluster and
writes the Parquet dataset as tasks complete, ``plots`` draws the maps (``smc-hil sweep-plot``).
"""
