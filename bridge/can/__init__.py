"""the CAN layer: codec (DBC fast path), E2E, transports, the embedded hub, wire time, faults."""
