"""Control laws of the paper (pure: state in, command out; no I/O, no FMU, no bus)."""
