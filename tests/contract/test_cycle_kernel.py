"""The compiled smc-dbc cycle (fmu_src/c/cycle/cycle.c) against the Python codec it mirrors
(bridge/can/frame_codec.py, bridge/can/e2e.py): the same doubles decoded, the same bytes encoded,
the same clamps counted, and every frame the Python path rejects left to it (issue 21).

In process: one unix bus node in a temporary directory gives the kernel its socket; the
datagrams are built here as the plant's node builds them and put into the kernel's buffer."""

from __future__ import annotations

import binascii
import collections
import functools
import math
import struct
from types import SimpleNamespace

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from bridge.can import codec as cc
from bridge.can import unix_bus as ub
from bridge.config.scenario import load_scenario, make_controller
from bridge.core.cycle import lockstep_expected
from bridge.protocols.smc_dbc import cycle_kernel as ck

PLANT_NODE = 0x1234ABCD
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(params=[False, True], ids=["classic", "fd"])
def kernel(request, tmp_path):
    """A kernel of the cartesian scenario over a unix bus node; its link stand-in as ``.link``."""
    fd = request.param
    bus = ub.UnixDatagramBus(str(tmp_path / "bus"), fd=fd)
    scenario = load_scenario("cartesian")
    ctrl = make_controller(scenario)
    codec = cc.Codec(fd=fd)
    link = SimpleNamespace(codec=codec, pdu_id=codec.frame(codec.measurement_pdu).frame_id,
                           realtime=True, period_s=1e-3, meas_names=ctrl.measurement_names,
                           transport=bus)
    kern = ck.CycleKernel(link, ctrl, scenario)
    kern.link = link
    yield kern
    kern.close()
    bus.shutdown()


@functools.cache
def _codec(fd: bool) -> cc.Codec:
    return cc.Codec(fd=fd)


def fresh_codec(fd: bool) -> cc.Codec:
    """The Python reference: a codec as new (the DBC parsed once per layout)."""
    codec = _codec(fd)
    codec.reset()
    return codec


def datagram(frames, first_seq: int) -> bytes:
    """The plant node's datagram of ``frames`` (Messages), as send_raw_frames packs it."""
    return b"".join(ub.DATAGRAM.pack(m.arbitration_id, len(m.data), ub.CANFD_FDF if m.is_fd else 0,
                                     0, 0, bytes(m.data), 0.0, PLANT_NODE, first_seq + i)
                    for i, m in enumerate(frames))


def put(kern, data: bytes) -> int:
    kern.rx[:len(data)] = data
    return len(data)


def start(kern, last_k: int, realtime: bool = True) -> None:
    """The kernel after cycle ``last_k`` was taken (counter last_k mod 256, seq 99)."""
    c = kern.cyc
    c.realtime, c.last_k, c.e2e_last = int(realtime), last_k, last_k % 256
    c.origin_known, c.origin, c.seq_last, c.serving = 1, PLANT_NODE, 99, 0


def bits(values) -> list[int]:
    """Doubles as their bit patterns: equal means bit for bit (signed zeros, NaN payloads)."""
    return np.asarray(values, dtype=np.float64).view(np.int64).tolist()


def in_range(sig):
    return st.floats(sig.minimum, sig.maximum, allow_nan=False)


@st.composite
def measurements(draw, codec):
    head = codec.fast[codec.frame(codec.measurement_pdu).frame_id]
    sigs = [*(head.extension.signals if head.extension else ()), *head.signals]
    return {s.name: draw(in_range(s)) for s in sigs}


@SETTINGS
@given(data=st.data(), k=st.integers(0, 100_000))
def test_decode_gives_the_python_codecs_doubles(kernel, data, k):
    codec = kernel.link.codec
    values = data.draw(measurements(codec))
    frames = fresh_codec(codec.fd).encode_pdu(codec.measurement_pdu, values, counter=k + 1)
    start(kernel, k)
    assert kernel.receive(kernel.ref, put(kernel, datagram(frames, 100))) == k + 1
    python = fresh_codec(codec.fd)
    out: dict = {}
    for m in frames:
        python.decode_raw_into(m.arbitration_id, m.data, out, newest=m.data[2])
    names = [*(s.name for s in (kernel.head.extension.signals if kernel.head.extension else ())),
             *(s.name for s in kernel.head.signals)]
    assert bits(kernel.cyc.values[:len(names)]) == bits([float(out[n]) for n in names])
    assert kernel.cyc.seq_last == 99 + len(frames) and kernel.cyc.e2e_last == (k + 1) % 256


finite_or_not = st.one_of(st.floats(-80.0, 80.0), st.sampled_from([math.nan, math.inf, -math.inf]),
                          st.floats(allow_nan=True, allow_infinity=True))


@SETTINGS
@given(u1=finite_or_not, u2=finite_or_not, k=st.integers(0, 1 << 40))
# quotients of exactly n + 1/2 (even n): round half to even, as Python's round()
@example(u1=5e-05, u2=-0.00025, k=0)
@example(u1=0.00125, u2=-0.00045000000000000004, k=255)
def test_encode_gives_the_python_codecs_bytes_and_clamps(kernel, u1, u2, k):
    c = kernel.cyc
    c.k = k
    for i, s in enumerate(kernel.cmd_fc.signals):
        c.values[ck.OUT0 + c.cmd_src[i]] = {"u1": u1, "u2": u2}[s.name]
        c.clamps[i] = 0
    kernel.lib.cycEncode(kernel.ref)
    python = fresh_codec(kernel.link.codec.fd)
    msg = python.encode_into(cc.COMMAND, {"u1": u1, "u2": u2}, counter=k)
    assert bytes(kernel.tx[8:8 + len(msg.data)]) == bytes(msg.data)
    can_id, length, flags = struct.unpack_from("=IBB", bytes(kernel.tx))
    assert (can_id, length) == (msg.arbitration_id, len(msg.data))
    assert flags == (ub.CANFD_FDF | ub.CANFD_BRS if msg.is_fd else 0)
    counted: collections.Counter[str] = collections.Counter()
    kernel.take_clamps(counted)
    assert counted == python.clamps


def python_accepts(kernel, frames, last_k: int, realtime: bool) -> bool:
    """The Python path's verdict on ``frames`` after cycle ``last_k`` (the link's arguments)."""
    python = fresh_codec(kernel.link.codec.fd)
    pdu_id = kernel.pdu_id
    python.receiver.last[pdu_id] = last_k % 256
    name = None
    for m in frames:
        counter = m.data[2] if len(m.data) > 2 else -1
        expected = newest = None
        if m.arbitration_id == pdu_id:
            if realtime:
                newest = counter
            else:
                expected = lockstep_expected(last_k, python.receiver.last.get(pdu_id), counter)
        name = python.decode_raw_into(m.arbitration_id, m.data, {}, expected, newest)
    return name == python.measurement_pdu


#: Counter steps after the last cycle: behind, repeated, next, the realtime window's edges.
STEPS = st.one_of(st.sampled_from([-128, -1, 0, 1, 2, 127, 128, 129, 255, 256, 257]), st.integers(-300, 300))


@SETTINGS
@given(data=st.data(), last_k=st.integers(0, 5000), step=STEPS,
       realtime=st.booleans(), flip=st.one_of(st.none(), st.tuples(st.integers(0, 63),
                                                                    st.integers(0, 7))))
def test_the_kernel_takes_exactly_what_the_python_path_accepts(kernel, data, last_k, step, realtime,
                                                               flip):
    """Counters behind, repeated, ahead (lockstep: only the next; realtime: up to 128 ahead) and
    single flipped bits (CRC, counter, payload): the kernel takes a PDU where the Python path
    accepts it and leaves it (SLOW, nothing changed) where the Python path rejects it."""
    codec = kernel.link.codec
    values = data.draw(measurements(codec))
    frames = fresh_codec(codec.fd).encode_pdu(codec.measurement_pdu, values, counter=last_k + step)
    frames = [can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data), is_fd=m.is_fd)
              for m in frames]
    if flip is not None:
        frame = frames[flip[0] % len(frames)]
        frame.data[flip[0] % len(frame.data)] ^= 1 << flip[1]
    start(kernel, last_k, realtime)
    before = bytes(kernel.cyc)
    got = kernel.receive(kernel.ref, put(kernel, datagram(frames, 100)))
    if python_accepts(kernel, frames, last_k, realtime):
        assert got == last_k + 1 + (step - 1) % 256
    else:
        assert got == ck.SLOW
        assert bytes(kernel.cyc)[:ck.Cyc.k.offset] == before[:ck.Cyc.k.offset]


@pytest.mark.parametrize("change", ["gap", "other node", "status frame", "own extension only"])
def test_datagrams_the_kernel_leaves_to_the_python_path(kernel, change):
    """A sequence gap, another node, a status frame with the PDU: the Python path's (it counts
    the gap, or decodes the status); an extension alone (classic) is held, no measurement."""
    codec = kernel.link.codec
    frames = list(codec.encode_pdu(codec.measurement_pdu, {}, counter=8))
    start(kernel, 7)
    seq, node = 100, PLANT_NODE
    if change == "gap":
        seq = 101
    elif change == "other node":
        node = PLANT_NODE + 1
    elif change == "status frame":
        frames.insert(0, codec.encode(cc.PLANT_STATUS, {"state": 1, "cycle_index": 8}))
    elif len(frames) == 1:
        pytest.skip("CAN FD: the PDU has no extension frame")
    else:
        frames = frames[:1]
    data = datagram(frames, seq)
    if node != PLANT_NODE:
        data = b"".join(data[i:i + 80] + struct.pack("=I", node) + data[i + 84:i + 88]
                        for i in range(0, len(data), 88))
    got = kernel.receive(kernel.ref, put(kernel, data))
    assert got == (ck.NONE if change == "own extension only" else ck.SLOW)


def test_the_crc_is_binascii_crc_hqx(kernel):
    payload = bytes(range(256)) * 2
    assert kernel.lib.cycCrc(payload, len(payload), 0xFFFF) == binascii.crc_hqx(payload, 0xFFFF)


@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime"])
@pytest.mark.parametrize("step", [-128, -1, 0, 1, 2, 127, 128, 129, 255, 256, 257])
def test_counter_steps_at_the_edges_are_judged_as_in_python(kernel, step, realtime):
    """Repeated (0, 256), the next (1, 257), the realtime window's last (128) and first stale
    (129) counters, after cycle 300."""
    codec = kernel.link.codec
    frames = fresh_codec(codec.fd).encode_pdu(codec.measurement_pdu, {"q1": 0.25}, counter=300 + step)
    start(kernel, 300, realtime)
    got = kernel.receive(kernel.ref, put(kernel, datagram(frames, 100)))
    accepted = python_accepts(kernel, frames, 300, realtime)
    assert accepted == (step % 256 == 1 if not realtime else 1 <= step % 256 <= 128)
    assert got == (301 + (step - 1) % 256 if accepted else ck.SLOW)
