"""What a smc-dbc receiver rejects beyond E2E (issue 20): values outside the DBC's ranges, and
a counter that repeats with different content (a masquerade), kept apart from a duplicate."""

from __future__ import annotations

import can
import cantools
import pytest

from bridge.can import codec as cc
from bridge.can.codec import Codec
from bridge.can.e2e import E2EReceiver, E2ESender, profile5_crc

DB = cantools.database.load_file(str(cc.DEFAULT_DBC))
MEAS = {"q1": 3.31, "q1_dot": 0.2, "lambda": 6.0, "echo_code": 0, "echo_counter": 6}


def _set_raw(data: bytearray, start: int, length: int, raw: int) -> None:
    """Write ``raw`` (two's complement) into bits ``start..start+length-1`` (little endian)."""
    whole = int.from_bytes(data, "little")
    mask = ((1 << length) - 1) << start
    whole = (whole & ~mask) | ((raw & ((1 << length) - 1)) << start)
    data[:] = whole.to_bytes(len(data), "little")


def _measurement_pdu(fd: bool, counter: int, signal: str | None = None, raw: int = 0,
                     values=MEAS) -> list[can.Message]:
    """The measurement PDU of ``counter`` with ``signal`` overwritten by ``raw`` and a valid CRC."""
    codec = Codec(fd=fd)
    frames = [can.Message(arbitration_id=m.arbitration_id, data=bytearray(m.data), is_fd=fd)
              for m in codec.encode_pdu(codec.measurement_pdu, values, counter)]
    head, *_ = [f for f in frames if f.arbitration_id != 385]
    if signal is not None:
        for f in frames:
            sig = next((s for s in DB.get_message_by_frame_id(f.arbitration_id).signals
                        if s.name == signal), None)
            if sig is not None:
                _set_raw(f.data, sig.start, sig.length, raw)
    ext = b"".join(bytes(f.data) for f in frames if f.arbitration_id == 385)
    crc = profile5_crc(bytes(head.data) + ext, head.arbitration_id)
    head.data[0], head.data[1] = crc & 0xFF, crc >> 8
    return frames


def _receive(codec: Codec, frames, **kw):
    out = None
    for f in frames:
        out = codec.decode(f, **kw)
    return out


# -- out of range ----------------------------------------------------------------------------
@pytest.mark.parametrize("fd", [False, True])
@pytest.mark.parametrize("signal, raw, what", [
    ("q1", -8_590_000_000, "q1 = -8.59 m, range +-8.5 m"),
    ("lambda", (1 << 29) - 1, "lambda = 107.37 N, range +-100 N"),
    ("q1_dot", -(1 << 29), "q1_dot = -2.147 m/s, range +-2.1 m/s"),
])
def test_a_measurement_outside_the_dbc_range_is_rejected_with_a_valid_crc(fd, signal, raw, what):
    codec = Codec(fd=fd)
    assert _receive(codec, _measurement_pdu(fd, 7, signal, raw), expected=7) is None, what
    assert codec.rejected()["out_of_range"] == 1
    assert codec.rejected()["corrupted"] == 0  # the CRC was right: a sender's value, refused
    assert codec.last_out_of_range.endswith(f".{signal}")


@pytest.mark.parametrize("fd", [False, True])
def test_an_out_of_range_pdu_does_not_consume_its_cycle(fd):
    codec = Codec(fd=fd)
    assert _receive(codec, _measurement_pdu(fd, 7, "q1", -8_590_000_000), expected=7) is None
    name, values = _receive(codec, _measurement_pdu(fd, 7), expected=7)
    assert values["q1"] == pytest.approx(3.31, abs=1e-9)
    assert codec.rejected()["repeated"] == 0 and codec.rejected()["masquerade"] == 0


def test_a_command_outside_the_dbc_range_is_rejected():
    codec = Codec()
    msg = codec.encode(cc.COMMAND, {"u1": 1.0, "u2": 2.0}, counter=3)
    _set_raw(msg.data, 24, 20, (1 << 19) - 1)  # u1 = 52.4287 N, range +-50 N
    crc = profile5_crc(bytes(msg.data), msg.arbitration_id)
    msg.data[0], msg.data[1] = crc & 0xFF, crc >> 8
    assert Codec().decode(msg, expected=3) is None
    rx = Codec()
    rx.decode(msg, expected=3)
    assert rx.rejected()["out_of_range"] == 1 and rx.last_out_of_range == "HIL_CMD.u1"


def test_an_unknown_status_code_is_out_of_range():
    msg = Codec().encode(cc.PLANT_STATUS, {"state": 0, "cycle_index": 0})
    msg.data[3] = 9  # no state 9 in the VAL_ table: [0|5] in the DBC
    crc = profile5_crc(bytes(msg.data), msg.arbitration_id)
    msg.data[0], msg.data[1] = crc & 0xFF, crc >> 8
    rx = Codec()
    assert rx.decode(msg) is None and rx.rejected()["out_of_range"] == 1


def test_the_reference_decode_rejects_out_of_range_alike():
    frames = _measurement_pdu(False, 7, "lambda", (1 << 29) - 1)
    fast, ref = Codec(), Codec()
    for f in frames:
        assert fast.decode(f, expected=7) is None and ref.reference_decode(f, expected=7) is None
    assert fast.rejected() == ref.rejected()


# -- repeated counter: duplicate or masquerade -----------------------------------------------
FID = 0x100


def _frame(counter: int, fill: int) -> bytearray:
    return E2ESender(FID).protect(bytes([0, 0, 0, fill, 1, 2, 3, 4]), counter)


def test_same_counter_same_content_is_repeated():
    rx = E2EReceiver()
    assert rx.check(FID, _frame(5, 0x11))
    assert not rx.check(FID, _frame(5, 0x11)) and rx.last_reason == "repeated"


def test_same_counter_other_content_is_a_masquerade_and_the_accepted_one_stays():
    rx = E2EReceiver()
    assert rx.check(FID, _frame(5, 0x11))
    assert not rx.check(FID, _frame(5, 0x22)) and rx.last_reason == "masquerade"
    assert rx.rejected["masquerade"] == 1 and rx.rejected["repeated"] == 0
    assert rx.check(FID, _frame(6, 0x33))  # the sequence goes on


def _wrap(rx: E2EReceiver, start: int, fill) -> None:
    """Accept one PDU per counter from ``start`` for one wrap (256 counters)."""
    for i in range(256):
        assert rx.check(FID, _frame((start + i) % 256, fill(i)), expected=(start + i) % 256)


def test_a_replay_one_wrap_old_is_told_apart_where_the_caller_can_still_use_the_genuine():
    rx = E2EReceiver()
    _wrap(rx, 0, lambda i: i)  # counters 0..255, content i
    replay = _frame(0, 0)  # the PDU of cycle 0 again, 256 cycles later, before the genuine one
    assert rx.check(FID, replay, expected=0)  # on arrival nothing tells it from a genuine one
    genuine = _frame(0, 0xAB)
    assert rx.check(FID, genuine, expected=1, replace=True) and rx.replaced
    assert rx.rejected["masquerade"] == 1
    assert rx.check(FID, _frame(1, 0xAC), expected=1) and not rx.replaced


def test_without_replace_the_second_pdu_is_a_masquerade_and_rejected():
    rx = E2EReceiver()
    _wrap(rx, 0, lambda i: i)
    assert rx.check(FID, _frame(0, 0), expected=0)
    assert not rx.check(FID, _frame(0, 0xAB), expected=1) and rx.last_reason == "masquerade"


def test_a_fresh_forgery_cannot_be_told_from_the_genuine_pdu():
    """Neither of two different PDUs with one counter is a copy of an earlier one: no way to
    tell which is genuine, so the first stays and the second is a masquerade even with replace."""
    rx = E2EReceiver()
    _wrap(rx, 0, lambda i: i)
    assert rx.check(FID, _frame(0, 0xF0), expected=0)
    assert not rx.check(FID, _frame(0, 0xF1), expected=1, replace=True)
    assert rx.last_reason == "masquerade" and not rx.replaced


def test_a_late_replay_after_the_genuine_pdu_is_a_masquerade_not_a_repeat():
    codec = Codec()
    old = [codec.reference_encode(cc.COMMAND, {"u1": 1.0}, counter=0)]
    rx = Codec()
    assert rx.decode(old[0], expected=0)
    for k in range(1, 257):
        assert rx.decode(codec.encode(cc.COMMAND, {"u1": 1.0 + k * 1e-3}, counter=k),
                         expected=k % 256) is not None
    assert rx.decode(old[0], expected=1) is None  # cycle 0's command, 256 cycles late
    assert rx.rejected()["masquerade"] == 1 and rx.rejected()["repeated"] == 0


# -- the DBC's own words ---------------------------------------------------------------------
def test_the_fd_frame_is_marked_fd_in_the_dbc_and_classic_frames_are_not():
    fd = {m.name for m in DB.messages if m.is_fd}
    assert fd == {"HIL_MEAS_FD"}


def test_the_head_comment_says_incomplete_as_the_receiver_counts():
    comment = DB.get_message_by_name("HIL_MEAS").comment
    assert "incomplete" in comment and "corrupted" not in comment
    codec = Codec()
    *_, head = _measurement_pdu(False, 3)
    assert codec.decode(head) is None and codec.rejected()["incomplete"] == 1
