"""The QEMU VM harness that runs the vcan-marked tests where the host kernel lacks SocketCAN."""
