"""Transport, codec and process orchestration: FMU stepping, CAN bus, HIL processes."""
