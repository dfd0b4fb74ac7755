"""the in-process closed loop and the plant FMU wrapper."""
