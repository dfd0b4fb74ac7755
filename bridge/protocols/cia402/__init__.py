"""CiA 402 (CANopen drive profile) path: master-side drive adapter, simulated drives and force
sensor, configured scaling and the safety layer. See docs/deploying.md."""
