"""Live fault injection: both real loops run in this process on a virtual bus (lockstep), while a
test-controlled injector puts corrupted, repeated, masquerading (a counter repeated with other
content), out-of-range (a value beyond the DBC range under a valid CRC), stale, out-of-sequence and
unknown frames on the bus mid-run. Each must be rejected and counted by reason, and the run must still equal the
in-process loop sample by sample.

Deterministic without sleeps: the injector acts inside the sending loop (a subclass hook), so its
frames sit in the receiver's queue in a known order relative to the genuine ones (one thread
sends both; the virtual bus delivers in send order), and lockstep paces the rest by protocol.
"""

from __future__ import annotations

import can
import pytest
from fixtures_bridge import assert_equals_simulate, rows, run_loops_in_process

from bridge.can import codec as cc
from bridge.can.e2e import profile5_crc
from bridge.can.transport import open_transport
from bridge.config.hil_config import load_hil_config
from bridge.protocols.smc_dbc.link import DbcPlantLink
from bridge.protocols.smc_dbc.plant_process import PlantLoop

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

DURATION_S = 0.2
#: Cycles at which faults are injected (mid-run, and twice: counts must add up).
FAULT_CYCLES = (60, 130)
UNKNOWN_ID = 0x7FF


class Injector:
    """Builds faulty copies of genuine frames and puts them on the bus (its own transport)."""

    def __init__(self, transport, codec: cc.Codec) -> None:
        self.bus, self.codec = transport, codec
        self.sent = {"corrupted": 0, "repeated": 0, "masquerade": 0, "stale": 0,
                     "out_of_sequence": 0, "unknown": 0, "incomplete": 0, "out_of_range": 0}

    def frames(self, name: str, values: dict, counter: int) -> list[can.Message]:
        """Copies of the frames of a PDU (a classic measurement: extension, then head)."""
        return [can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data),
                            is_extended_id=False)
                for m in self.codec.encode_pdu(name, values, counter=counter % 256)]

    def before(self, name: str, values: dict, k: int) -> None:
        """Faults that precede the genuine frame of cycle k (the receiver expects counter k)."""
        *ext, bad = self.frames(name, values, k)
        bad.data[4] ^= 0x10  # a payload bit flipped after the CRC was computed
        if name != cc.COMMAND:  # a lockstep plant takes a corrupted command as CMD(k), lost
            self._send(ext + [bad], "corrupted")  # (b6c46c4, tests/system/test_lockstep_lost_pdu.py)
        self._send(self.frames(name, values, k - 3), "stale")
        self._send(self.frames(name, values, k + 5), "out_of_sequence")
        if ext:  # a head whose extension was lost
            self._send(self.frames(name, values, k)[-1:], "incomplete")
        self._send([can.Message(arbitration_id=UNKNOWN_ID, data=bytes(8), is_extended_id=False)],
                   "unknown")
        self._send(self.out_of_range(name, values, k), "out_of_range")

    def out_of_range(self, name: str, values: dict, k: int) -> list[can.Message]:
        """The PDU of cycle k with the head's last signal at its largest raw value (beyond the
        DBC's max: the raw bits span more than the range) and a CRC made to match."""
        *ext, head = self.frames(name, values, k)
        sig = max(self.codec.frame(name).signals, key=lambda s: s.start)
        whole = int.from_bytes(head.data, "little") & ~(((1 << sig.length) - 1) << sig.start)
        head.data[:] = (whole | ((1 << (sig.length - 1)) - 1) << sig.start).to_bytes(8, "little")
        crc = profile5_crc(bytes(head.data) + b"".join(bytes(e.data) for e in ext),
                           head.arbitration_id)
        head.data[0], head.data[1] = crc & 0xFF, crc >> 8
        return ext + [head]

    def after(self, name: str, values: dict, k: int) -> None:
        """A duplicate of the genuine frame of cycle k, sent right after it, then a frame with
        its counter and other content (a replay from 256 cycles back would look so)."""
        self._send(self.frames(name, values, k), "repeated")
        other = {n: v + 1e-3 if n in ("u1", "q1") else v for n, v in values.items()}
        self._send(self.frames(name, other, k), "masquerade")

    def _send(self, msgs: list[can.Message], reason: str) -> None:
        for msg in msgs:
            self.bus.send(msg)
        self.sent[reason] += 1


def _config(channel: str) -> dict:
    return load_hil_config(None, ["bus.transport=virtual", f"bus.channel={channel}",
                                  "timing.lockstep_timeout_s=10"], DURATION_S)


@pytest.fixture
def injector_bus(virtual_bus_cfg):
    with open_transport(virtual_bus_cfg) as bus:
        yield virtual_bus_cfg.channel, bus


def test_faulty_commands_are_rejected_by_reason_and_change_nothing(tmp_path, injector_bus):
    channel, bus = injector_bus
    injector = Injector(bus, cc.Codec())

    class InjectingLink(DbcPlantLink):
        def send_command(self, k, cmd):
            if k in FAULT_CYCLES:
                injector.before(cc.COMMAND, cmd, k)
            super().send_command(k, cmd)
            if k in FAULT_CYCLES:
                injector.after(cc.COMMAND, cmd, k)

    assert run_loops_in_process(tmp_path, _config(channel), PlantLoop, InjectingLink) == (0, 0)
    plant = __import__("json").loads((tmp_path / "plant_stats.json").read_text())
    assert plant["frames_rejected"] == injector.sent
    assert injector.sent == {r: len(FAULT_CYCLES) * (r not in ("incomplete", "corrupted"))
                             for r in injector.sent}
    assert_equals_simulate(tmp_path, None, DURATION_S)


def test_faulty_measurements_are_rejected_by_reason_and_change_nothing(tmp_path, injector_bus):
    channel, bus = injector_bus
    injector = Injector(bus, cc.Codec())

    class InjectingPlant(PlantLoop):
        def publish(self, k, outputs):
            if k in FAULT_CYCLES:
                injector.before(self.pdu, {**outputs, **self.echo}, k)
            super().publish(k, outputs)
            if k in FAULT_CYCLES:
                injector.after(self.pdu, {**outputs, **self.echo}, k)

    cfg = _config(channel)
    assert run_loops_in_process(tmp_path, cfg, InjectingPlant, DbcPlantLink) == (0, 0)
    ctrl = __import__("json").loads((tmp_path / "controller_stats.json").read_text())
    assert ctrl["frames_rejected"] == injector.sent
    assert injector.sent == {r: len(FAULT_CYCLES) for r in injector.sent}
    assert ctrl["incomplete_cycles"] == len(FAULT_CYCLES)
    assert_equals_simulate(tmp_path, None, DURATION_S)
    assert len(rows(tmp_path / "controller.csv")) == round(DURATION_S * 1000) + 1
