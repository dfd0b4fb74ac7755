"""the core room: pure rules every other room obeys (the cycle contract); no I/O, no clock."""
