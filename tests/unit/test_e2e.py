"""E2E profile 5: the receiver rejects and counts each fault kind, and never acts on it."""

from __future__ import annotations

import pytest
from cantools.autosar.end_to_end import check_profile5_crc, compute_profile5_crc

from bridge.can import codec as cc
from bridge.can.e2e import E2EReceiver, E2ESender, profile5_crc

FID = 0x181


def _frame(counter, payload=b"\x00\x00\x00\x11\x22\x33\x44\x55", fid=FID):
    return E2ESender(fid).protect(payload, counter)


@pytest.fixture
def rx():
    r = E2EReceiver()
    assert r.check(FID, _frame(10))
    return r


def test_next_counter_is_accepted(rx):
    assert rx.check(FID, _frame(11)) and rx.last[FID] == 11


def test_counter_wraps_at_256():
    r = E2EReceiver()
    assert r.check(FID, _frame(255)) and r.check(FID, _frame(0))


@pytest.mark.parametrize("flip_byte", [0, 1, 2, 5, 7])
def test_corrupted_frame_is_rejected(rx, flip_byte):
    data = _frame(11)
    data[flip_byte] ^= 0x04
    assert not rx.check(FID, data)
    assert rx.last_reason == "corrupted" and rx.rejected["corrupted"] == 1
    assert rx.last[FID] == 10  # not acted on


def test_frame_of_another_id_fails_the_crc(rx):
    assert not rx.check(FID, _frame(11, fid=0x182)) and rx.last_reason == "corrupted"


def test_repeated_frame_is_rejected(rx):
    assert not rx.check(FID, _frame(10)) and rx.rejected["repeated"] == 1


def test_stale_frame_is_rejected(rx):
    assert not rx.check(FID, _frame(7)) and rx.rejected["stale"] == 1
    assert rx.last[FID] == 10


def test_out_of_sequence_is_rejected_then_resynchronised(rx):
    assert not rx.check(FID, _frame(14)) and rx.rejected["out_of_sequence"] == 1
    assert rx.check(FID, _frame(15))


def test_expected_counter_given_by_the_caller(rx):
    assert not rx.check(FID, _frame(11), expected=12) and rx.last_reason == "stale"
    assert rx.check(FID, _frame(12), expected=12)


def test_codec_counts_rejects_by_reason(codec):
    msg = codec.encode(cc.COMMAND, {"u1": 1.0}, counter=4)
    assert codec.decode(msg, expected=4) is not None
    assert codec.decode(msg, expected=5) is None
    msg.data[4] ^= 1
    assert codec.decode(msg) is None
    assert codec.rejected() == {"corrupted": 1, "repeated": 1, "masquerade": 0, "stale": 0,
                                "out_of_sequence": 0, "unknown": 0, "incomplete": 0,
                                "out_of_range": 0}


def test_short_frame_is_corrupted(codec):
    msg = codec.encode(cc.PLANT_STATUS, {"cycle_index": 3}, counter=3)
    msg.data = msg.data[:4]
    msg.dlc = 4
    assert codec.decode(msg) is None and codec.rejected()["corrupted"] == 1


@pytest.mark.parametrize("fid", [m.frame_id for m in cc.Codec().db.messages])
def test_crc_equals_cantools_profile5(fid):
    rng = __import__("random").Random(fid)
    for length in (4, 7, 8):
        payload = bytes(rng.randrange(256) for _ in range(length))
        assert profile5_crc(payload, fid) == compute_profile5_crc(payload, fid)


def test_protected_frame_passes_cantools_check():
    assert check_profile5_crc(bytes(_frame(200)), FID)


@pytest.mark.parametrize("counter, ok, reason", [
    (11, True, None), (13, True, None),           # in (last, newest]: cycles may be skipped
    (14, False, "out_of_sequence"),               # after the newest published cycle
    (10, False, "repeated"), (9, False, "stale")])
def test_window_accepts_any_counter_up_to_newest(rx, counter, ok, reason):
    assert rx.check(FID, _frame(counter), newest=13) is ok
    assert rx.last_reason == reason
    assert rx.last[FID] == (counter if ok else 10)  # a reject never moves the window


def test_window_wraps_at_256():
    r = E2EReceiver()
    assert r.check(FID, _frame(254), newest=254)
    assert r.check(FID, _frame(1), newest=2) and not r.check(FID, _frame(255), newest=2)
    assert r.last_reason == "stale"


@pytest.mark.parametrize("counter, reason", [(11 + 127, "out_of_sequence"), (11 + 128, "stale")])
def test_half_window_splits_lost_frames_from_late_ones(rx, counter, reason):
    # expected 11: up to 127 ahead means frames were lost, 128 ahead is 128 behind (a late one)
    assert not rx.check(FID, _frame(counter)) and rx.last_reason == reason


def test_rejects_of_one_reason_accumulate(rx):
    for counter in (7, 8, 10):
        rx.check(FID, _frame(counter))
    assert rx.rejected == {"corrupted": 0, "repeated": 1, "masquerade": 0, "stale": 2,
                           "out_of_sequence": 0}


def test_last_reason_is_cleared_by_an_accepted_frame(rx):
    assert not rx.check(FID, _frame(10)) and rx.last_reason == "repeated"
    assert rx.check(FID, _frame(11)) and rx.last_reason is None


def test_running_counter_starts_at_0_and_wraps_after_255():
    tx = E2ESender(FID)
    counters = [tx.protect(bytes(8))[2] for _ in range(258)]
    assert counters[:2] == [0, 1] and counters[255:] == [255, 0, 1]


def test_given_counter_is_taken_mod_256_and_leaves_the_running_one():
    tx = E2ESender(FID)
    assert tx.protect(bytes(8), counter=300)[2] == 300 - 256
    assert tx.protect(bytes(8))[2] == 0


def test_reset_of_one_id_forgets_that_id_only(rx):
    other = 0x182
    assert rx.check(other, _frame(50, fid=other))
    rx.reset(FID)
    assert rx.check(FID, _frame(200))                        # accepted as a start
    assert not rx.check(other, _frame(50, fid=other)) and rx.last_reason == "repeated"
    rx.reset()
    assert rx.check(other, _frame(50, fid=other)) and rx.check(FID, _frame(200))


def test_frame_without_a_counter_byte_is_corrupted_even_if_its_crc_matches(rx):
    crc = profile5_crc(b"\x00\x00", FID)                     # CRC of no data bytes
    assert not rx.check(FID, bytes((crc & 0xFF, crc >> 8)))
    assert rx.last_reason == "corrupted"


def test_crc_covers_both_bytes_of_the_data_id():
    # frames 0x181 and 0x281 differ in the high byte of the ID only
    payload = _frame(3)
    assert not E2EReceiver().check(0x281, payload) and E2EReceiver().check(FID, payload)
