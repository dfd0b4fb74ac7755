"""Codec behaviour the older tests let mutants through (found with ``make mutation``).

Only the public behaviour: encode / decode / clamp / quantize / E2E counts, so any codec
implementation (cantools, the compiled fast path) must pass. Expected values come from the DBC's
stated layout (README: u1, u2 20 bit at 1e-4 N over +-50 N; q1 40 bit at 1e-9 m over +-100 m;
cycle_index and state integers; bytes 0-1 CRC, byte 2 the alive counter).
"""

from __future__ import annotations

import can
import pytest

from bridge.can import codec as cc
from bridge.can.codec import Codec
from bridge.can.e2e import COUNTER_BYTE, E2ESender
from smc_hil.errors import ConfigError


@pytest.fixture
def codec() -> Codec:
    return Codec()


def test_a_signal_left_out_is_sent_as_zero(codec):
    assert codec.decode(codec.encode(cc.COMMAND, {"u1": 1.5}, counter=0)) == \
        (cc.COMMAND, {"u1": 1.5, "u2": 0.0})


def test_values_are_rounded_to_the_dbc_resolution(codec):
    # 1.23456789 N / 1e-4 N = 12345.6789 -> 12346 -> 1.2346 N; q1: 1e-9 m steps
    assert codec.quantize_command({"u1": 1.23456789, "u2": -0.00004})["u1"] == pytest.approx(
        1.2346, abs=1e-12)
    assert codec.quantize_measurement({"q1": 0.1234567891234})["q1"] == pytest.approx(
        0.123456789, abs=1e-15)


def test_integer_signals_decode_as_integers(codec):
    frame = codec.encode(cc.PLANT_STATUS, {"state": 1.0, "cycle_index": 70000.0}, counter=0)
    _, values = codec.decode(frame)
    assert values == {"state": 1, "cycle_index": 70000}
    assert all(isinstance(v, int) for v in values.values())


def test_running_counter_is_per_frame_and_advances(codec):
    cmd = [codec.encode(cc.COMMAND, {"u1": 0.0}).data[COUNTER_BYTE] for _ in range(3)]
    status = codec.encode(cc.CTRL_STATUS, {"state": 0.0}).data[COUNTER_BYTE]
    assert cmd == [0, 1, 2] and status == 0


def test_clamps_accumulate_per_signal_and_clamp_can_leave_them_uncounted(codec):
    for u1 in (60.0, -70.0):
        codec.encode(cc.COMMAND, {"u1": u1, "u2": 1.0})
    assert codec.clamp(cc.COMMAND, {"u1": 99.0}, count=False) == {"u1": 50.0, "u2": 0.0}
    assert dict(codec.clamps) == {"HIL_CMD.u1": 2}
    assert codec.clamp(cc.COMMAND, {"u2": -99.0}) == {"u1": 0.0, "u2": -50.0}   # counts by default
    assert dict(codec.clamps) == {"HIL_CMD.u1": 2, "HIL_CMD.u2": 1}


def test_quantize_counts_its_clamps_apart_from_the_bus(codec):
    assert codec.quantize_command({"u1": 80.0, "u2": -80.0}) == {"u1": 50.0, "u2": -50.0}
    assert codec.quantize_measurement({"q1": 1.0}) == {"q1": 1.0}
    assert codec.quantize_clamps == 2 and sum(codec.clamps.values()) == 0


@pytest.mark.parametrize("kind", ["is_error_frame", "is_remote_frame"])
def test_error_and_remote_frames_are_unknown_not_decoded(codec, kind):
    msg = codec.encode(cc.COMMAND, {"u1": 1.0}, counter=0)
    setattr(msg, kind, True)
    assert codec.decode(msg) is None
    assert codec.rejected()["unknown"] == 1 and codec.receiver.last == {}


def test_a_frame_longer_than_the_dbc_says_is_corrupted(codec):
    msg = codec.encode(cc.COMMAND, {"u1": 1.0}, counter=0)
    msg.data = bytearray(msg.data) + b"\x00"
    msg.dlc = len(msg.data)
    assert codec.decode(msg) is None and codec.rejected()["corrupted"] == 1


def test_frame_from_another_encoder_is_checked_by_its_e2e(codec):
    # a frame built outside the codec (cantools layout + E2E sender) decodes; a repeat does not
    raw = codec.frame(cc.COMMAND).encode({"crc": 0, "counter": 0, "u1": -2.5, "u2": 0.25})
    msg = can.Message(arbitration_id=0x100, is_extended_id=False,
                      data=E2ESender(0x100).protect(raw, counter=9))
    assert codec.decode(msg) == (cc.COMMAND, {"u1": -2.5, "u2": 0.25})
    assert codec.decode(msg) is None and codec.rejected()["repeated"] == 1


def test_reset_forgets_counts_counters_and_e2e_state(codec):
    first = codec.encode(cc.COMMAND, {"u1": 99.0})
    codec.decode(first)
    codec.decode(first)                                  # a repeat, rejected
    codec.decode(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
    codec.quantize_command({"u1": 99.0})
    codec.reset()
    assert (dict(codec.clamps), codec.quantize_clamps) == ({}, 0)
    assert set(codec.rejected().values()) == {0}
    again = codec.encode(cc.COMMAND, {"u1": 99.0})
    assert again.data == first.data                      # counter 0 again
    assert codec.decode(again) is not None               # not a repeat of the old frame


def test_counter_of_reads_byte_2_or_minus_one(codec):
    assert codec.counter_of(codec.encode(cc.COMMAND, {}, counter=77)) == 77
    short = can.Message(arbitration_id=0x100, data=b"\x01\x02", is_extended_id=False)
    assert codec.counter_of(short) == -1


def test_fd_codec_sends_fd_frames_with_bit_rate_switch():
    msg = Codec(fd=True).encode(cc.COMMAND, {"u1": 1.0}, counter=0)
    assert msg.is_fd and msg.bitrate_switch and not msg.is_extended_id
    classic = Codec().encode(cc.COMMAND, {"u1": 1.0}, counter=0)
    assert not classic.is_fd and not classic.bitrate_switch and classic.data == msg.data


def test_data_frames_are_the_per_cycle_frames_not_the_status_frames(codec):
    assert codec.data_frames(cc.CONTROLLER, ["u1", "u2"]) == (cc.COMMAND,)
    # whatever the layout, only frames that carry a wanted name
    for name in ("q1", "lambda"):
        frames = codec.data_frames(cc.PLANT, [name])
        assert frames and all(name in codec.payload_names(f) for f in frames), (name, frames)
    with pytest.raises(ConfigError, match=r"cycle_index.*\(allowed: signals of the DBC\)"):
        codec.data_frames(cc.CONTROLLER, ["cycle_index"])
