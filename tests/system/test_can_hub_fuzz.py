"""Fuzz test of the embedded hub's wire protocol (hypothesis): random bytes and random
WebSocket frames from a raw socket client, before and after it joins. The hub must survive every
case and a well-behaved client must receive every frame of another well-behaved one, in order."""

from __future__ import annotations

import itertools
import json
import struct

import can
import pytest
from can_hub_helpers import WAIT_S, RawClient, binary_can, bus_cfg, masked, open_transport, running_hub
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.usefixtures("bridge_leak_check")

#: The well-behaved sender's frames: an ID and a magic no random case produces by chance.
PROBE_ID, MAGIC = 0x1ABCDEF0, b"\xa5\x5a"
PROBES = itertools.count(1)

events = st.fixed_dictionaries({"type": st.sampled_from(
    ["bus_request", "message", "periodic_start", "periodic_stop", "error", "x"])}, optional={
    "payload": st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                            lambda inner: st.lists(inner, max_size=4)
                            | st.dictionaries(st.text(max_size=12), inner, max_size=4),
                            max_leaves=12)})
can_payloads = st.builds(
    binary_can, arb_id=st.integers(0, 2 ** 32 - 1), data=st.binary(max_size=70),
    flags=st.integers(0, 255), dlc=st.none() | st.integers(0, 255))
payloads = st.one_of(
    st.binary(max_size=200),
    can_payloads,
    can_payloads.flatmap(lambda p: st.integers(0, len(p)).map(lambda n: p[:n])),  # truncated
    st.binary(max_size=20).map(lambda tail: b"\x01" + tail),  # short "CAN frame" type byte
    events.map(lambda e: json.dumps(e).encode()),
    st.integers(1, 70_000).map(lambda n: b"[" * n))  # nesting past the recursion limit
header_values = st.binary(max_size=40).map(lambda v: v.replace(b"\r", b"").replace(b"\n", b""))


@st.composite
def frames(draw) -> bytes:
    """One client frame: mostly well-formed, sometimes with a lying header."""
    opcode = draw(st.sampled_from([0x0, 0x1, 0x2, 0x3, 0x8, 0x9, 0xA, 0xF]))
    payload = draw(payloads)
    wire = masked(opcode, payload, fin=draw(st.booleans() | st.just(True)))
    if draw(st.integers(0, 9)) == 0:  # flip header bits: RSV, mask, lengths
        wire = bytes([wire[0] ^ draw(st.integers(0, 255)), wire[1] ^ draw(st.integers(0, 255))]) \
            + wire[2:]
    return wire


cases = st.fixed_dictionaries({
    "upgrade": st.sampled_from(["ours", "json", "raw bytes", "random headers"]),
    "headers": st.tuples(header_values, header_values),
    "join": st.booleans(),
    "garbage": st.lists(frames() | st.binary(min_size=1, max_size=64), max_size=6)})


@pytest.fixture
def bus():  # one hub for all examples (hypothesis runs them in one call)
    with running_hub() as hub:
        a, b = open_transport(bus_cfg(hub.port)), open_transport(bus_cfg(hub.port))
        with a, b:
            yield hub, a, b


def probe(a, b, seq: int) -> list[int]:
    """``a`` sends probe ``seq``; the probe numbers ``b`` receives until that one (other
    frames, forwarded from a fuzz case, are skipped)."""
    a.send(can.Message(arbitration_id=PROBE_ID, data=MAGIC + struct.pack(">I", seq)))
    seen = []
    while (m := b.recv(WAIT_S)) is not None:
        if m.arbitration_id == PROBE_ID and bytes(m.data[:2]) == MAGIC:
            seen.append(struct.unpack(">I", bytes(m.data[2:6]))[0])
            if seen[-1] == seq:
                break
    return seen


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(case=cases)
def test_hub_survives_random_clients_and_loses_no_frame(bus, case):
    hub, a, b = bus
    with RawClient(hub.port) as raw:
        if case["upgrade"] == "raw bytes":
            raw.send(b"".join(case["garbage"]) + b"\r\n\r\n")
        elif case["upgrade"] == "random headers":  # random Sec-WebSocket-Protocol and -Key
            raw.upgrade(*case["headers"])
        else:
            protocol = b"can.binary+json.v1" if case["upgrade"] == "ours" else b"can.json.v1"
            if case["join"]:
                raw.join(protocol=protocol)
            else:
                raw.upgrade(protocol)
            for wire in case["garbage"]:
                try:
                    raw.send(wire)
                except OSError:  # the hub closed this connection: its right
                    break
        seq = next(PROBES)
        assert probe(a, b, seq) == [seq]
    assert hub.thread.is_alive()
