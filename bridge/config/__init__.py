"""The resolved configuration of a run: HIL config schema and loading, the scenario files, the run.toml
written into each run folder."""
