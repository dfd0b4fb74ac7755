"""The codec's fast path equals its reference (cantools + bridge/can/e2e.py) byte for byte.

Randomized over every payload signal of every frame: representable values over the full raw
range, values beyond the range (clamped), non-finite values, missing signals; arbitrary received
payloads (every raw bit pattern, with a valid and with a broken CRC).
"""

from __future__ import annotations

import math

import can
import cantools
import pytest
from cantools.autosar.end_to_end import check_profile5_crc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.can import codec as cc
from bridge.can.e2e import E2ESender
from smc_hil.errors import ConfigError

DB = cantools.database.load_file(str(cc.DEFAULT_DBC))
FRAMES = [m.name for m in DB.messages]
SETTINGS = settings(max_examples=100, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def _payload(name):
    return [s for s in DB.get_message_by_name(name).signals if s.name not in cc.HEADER]


def _value(sig) -> st.SearchStrategy:
    lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi_raw = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    span = sig.maximum - sig.minimum
    return st.one_of(
        st.integers(lo_raw, hi_raw).map(lambda r: r * sig.scale + sig.offset),  # representable
        st.floats(sig.minimum - span, sig.maximum + span),                      # and beyond
        st.sampled_from([sig.minimum, sig.maximum, math.nan, math.inf, -math.inf, -0.0]))


@st.composite
def _values(draw, name):
    out = {}
    for sig in _payload(name):
        if draw(st.integers(0, 9)):  # now and then a signal is missing (encoded as 0)
            out[sig.name] = draw(_value(sig))
    return out


def _same(a: dict, b: dict) -> bool:
    """Equal values of equal types (an int is not the float 1.0, 0.0 is not -0.0)."""
    return a.keys() == b.keys() and all(
        type(a[k]) is type(b[k]) and repr(a[k]) == repr(b[k]) for k in a)


FAST, REF = cc.Codec(), cc.Codec()


def _pair() -> tuple[cc.Codec, cc.Codec]:
    """The fast and the reference codec, both as new (a DBC parse per example is too slow)."""
    FAST.reset()
    REF.reset()
    return FAST, REF


def test_every_frame_is_compiled():
    # Otherwise the tests below would compare cantools with itself.
    assert sorted(f.name for f in cc.Codec().fast.values()) == sorted(FRAMES)


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data(), counter=st.one_of(st.none(), st.integers(0, 10_000)))
def test_encode_equals_cantools_and_counts_the_same_clamps(name, data, counter):
    values = data.draw(_values(name))
    fast, ref = _pair()
    got = fast.encode(name, values, counter)
    want = ref.reference_encode(name, values, counter)
    assert bytes(got.data) == bytes(want.data)
    assert (got.arbitration_id, got.is_fd, got.is_extended_id) == \
        (want.arbitration_id, want.is_fd, want.is_extended_id)
    assert fast.clamps == ref.clamps
    again = fast.encode_into(name, values, counter)
    assert bytes(again.data) == bytes(want.data) or counter is None  # running counter moved


def _frame(name: str, data: bytes) -> can.Message:
    return can.Message(arbitration_id=DB.get_message_by_name(name).frame_id,
                       data=bytearray(data), is_extended_id=False)


def _outside_dbc_range(name, payload, ext, ext_raw) -> bool:
    """Some signal of the PDU decodes (cantools) outside its DBC [min, max]."""
    frames = [(name, bytes(payload))] + [(e, ext_raw) for e in ext]
    for frame, data in frames:
        msg = DB.get_message_by_name(frame)
        values = msg.decode(data, decode_choices=False, scaling=True)
        if any(not sig.minimum <= values[sig.name] <= sig.maximum for sig in msg.signals):
            return True
    return False


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data(), counter=st.integers(0, 255), broken=st.booleans())
def test_decode_of_any_payload_equals_cantools(name, data, counter, broken):
    msg = DB.get_message_by_name(name)
    raw = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ext = FAST.pdu_frames(name)[:-1] if name in FAST.pdu_frames(name) else ()
    ext_raw = b"".join(data.draw(st.binary(min_size=8, max_size=8)) for _ in ext)
    fast, ref = _pair()
    if ext:  # the extension arrives first; the head's CRC covers it
        assert fast.decode(_frame(ext[0], ext_raw)) is None
        assert ref.reference_decode(_frame(ext[0], ext_raw)) is None
    payload = E2ESender(msg.frame_id).protect(raw + ext_raw, counter)[:msg.length] \
        if "counter" in [s.name for s in msg.signals] else bytearray(raw)
    if broken:
        payload[data.draw(st.integers(0, msg.length - 1))] ^= 1 << data.draw(st.integers(0, 7))
    frame = _frame(name, payload)
    got, want = fast.decode(frame), ref.reference_decode(frame)
    assert (got is None) == (want is None)
    if name not in FAST._extension_names():  # an extension waits for its head: always None
        assert (want is None) == (broken or _outside_dbc_range(name, payload, ext, ext_raw))
    if want is not None:
        assert got[0] == want[0] and _same(got[1], want[1])
    assert fast.rejected() == ref.rejected()


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data())
def test_quantize_equals_cantools(name, data):
    values = {k: v for k, v in data.draw(_values(name)).items()}
    fast, ref = _pair()
    assert _same(fast.quantize(name, values), ref.reference_quantize(name, values))
    assert fast.quantize_clamps == ref.quantize_clamps


def test_encode_into_reuses_one_message_per_frame(codec):
    first = codec.encode_into(cc.COMMAND, {"u1": 1.0, "u2": 2.0}, counter=1)
    second = codec.encode_into(cc.COMMAND, {"u1": -1.0, "u2": 0.5}, counter=2)
    assert first is second and codec.decode(second, expected=2)[1] == {"u1": -1.0, "u2": 0.5}
    fresh = codec.encode(cc.COMMAND, {"u1": 3.0, "u2": 0.0}, counter=3)
    fresh.data[3] ^= 0xFF  # a copy: the caller may keep or change it
    assert fresh is not second and codec.decode(second, expected=3)[1] == {"u1": 3.0, "u2": 0.0}


def test_fast_frames_pass_cantools_profile5_check(codec):
    heads = [fc for fc in codec.fast.values() if fc.has_header]
    assert len(heads) == 5
    for fc in heads:
        *ext, head = codec.encode_pdu(fc.name, {"q1": 1.5, "lambda": -2.0}, counter=77)
        pdu = bytes(head.data) + b"".join(bytes(m.data) for m in ext)
        assert check_profile5_crc(pdu, fc.frame_id), fc.name


def _classic_pdu(codec, k):
    return [can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data))
            for m in codec.encode_pdu("HIL_MEAS", {"q1": 0.001 * k, "lambda": 6.0}, counter=k)]


def test_head_without_its_extension_is_incomplete_not_acted_on(codec):
    rx = cc.Codec()
    ext, head = _classic_pdu(codec, 1)
    assert rx.decode(head) is None and rx.rejected()["incomplete"] == 1
    assert rx.decode(ext) is None and rx.decode(head)[1]["q1"] == 0.001
    assert rx.decode(head) is None and rx.rejected()["incomplete"] == 2  # extension used up


def test_extension_of_another_cycle_fails_the_crc(codec):
    rx = cc.Codec()
    ext1, _ = _classic_pdu(codec, 1)
    _, head2 = _classic_pdu(codec, 2)
    rx.decode(ext1)
    assert rx.decode(head2) is None and rx.rejected()["corrupted"] == 1


def _dbc_with(tmp_path, old, new):
    text = cc.DEFAULT_DBC.read_text()
    assert old in text
    path = tmp_path / "changed.dbc"
    path.write_text(text.replace(old, new))
    return path


def test_header_out_of_place_is_a_config_error(tmp_path):
    path = _dbc_with(tmp_path, 'BO_ 256 HIL_CMD: 8 CONTROLLER\n SG_ crc : 0|16@1+ (1,0) [0|65535]'
                     ' "1" PLANT\n SG_ counter : 16|8@1+',
                     'BO_ 256 HIL_CMD: 8 CONTROLLER\n SG_ crc : 8|16@1+ (1,0) [0|65535]'
                     ' "1" PLANT\n SG_ counter : 0|8@1+')
    with pytest.raises(ConfigError, match=r"^changed\.dbc: HIL_CMD\.counter: at bit 0, 8 bits .*bit 16, 8 bits"):
        cc.Codec(path)


def test_range_beyond_the_bits_is_a_config_error(tmp_path):
    path = _dbc_with(tmp_path, 'u1 : 24|20@1- (0.0001,0) [-50|50]',
                     'u1 : 24|20@1- (0.0001,0) [-60|60]')
    with pytest.raises(ConfigError, match=r"^changed\.dbc: HIL_CMD\.u1: range \[-60, 60\] needs raw"):
        cc.Codec(path)
