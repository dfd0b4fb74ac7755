"""The codec's fast path equals its reference (cantools + bridge/e2e.py) byte for byte.

Randomized over every payload signal of every frame: representable values over the full raw
range, values beyond the range (clamped), non-finite values, missing signals; arbitrary received
payloads (every raw bit pattern, with a valid and with a broken CRC).
"""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge import codec as cc
from bridge.e2e import E2ESender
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


@pytest.mark.parametrize("name", FRAMES)
@SETTINGS
@given(data=st.data(), counter=st.integers(0, 255), broken=st.booleans())
def test_decode_of_any_payload_equals_cantools(name, data, counter, broken):
    msg = DB.get_message_by_name(name)
    raw = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    payload = E2ESender(msg.frame_id).protect(raw, counter)
    if broken:
        payload[data.draw(st.integers(0, msg.length - 1))] ^= 1 << data.draw(st.integers(0, 7))
    frame = REF.reference_encode(name, {}, 0)
    frame.data = payload
    fast, ref = _pair()
    got, want = fast.decode(frame), ref.reference_decode(frame)
    assert (got is None) == (want is None)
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
    from cantools.autosar.end_to_end import check_profile5_crc
    for fc in codec.fast.values():
        msg = codec.encode(fc.name, {}, counter=77)
        assert check_profile5_crc(bytes(msg.data), fc.frame_id), fc.name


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
