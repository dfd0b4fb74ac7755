"""The CAN codec: round trip of every frame over its full range, clamping, golden bytes."""

from __future__ import annotations

import can
import cantools
import pytest

from bridge.can import codec as cc
from bridge.can.codec import Codec, cycle_load, frame_bits
from bridge.config.scenario import load_scenario
from smc_hil.errors import ConfigError

DB = cantools.database.load_file(str(cc.DEFAULT_DBC))
FRAMES = [m.name for m in DB.messages]


def _payload_signals(name):
    return [s for s in DB.get_message_by_name(name).signals if s.name not in cc.HEADER]


HEADS = [n for n in FRAMES if n not in cc.Codec()._extension_names()]


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("where", ["minimum", "maximum", "middle"])
def test_round_trip_over_full_range(codec, name, where):
    values, scale = {}, {}
    for s in (s for n in codec.pdu_frames(name) for s in _payload_signals(n)):
        v = {"minimum": s.minimum, "maximum": s.maximum}.get(where, (s.minimum + s.maximum) / 3)
        values[s.name] = round(v / s.scale) * s.scale  # a representable value
        scale[s.name] = s.scale
    *ext, head = codec.encode_pdu(name, values)
    assert all(codec.decode(m) is None for m in ext)  # an extension waits for its head
    got = codec.decode(head)
    assert got is not None and got[0] == name
    for key, value in values.items():
        assert got[1][key] == pytest.approx(value, abs=scale[key] / 2)
    assert not codec.clamps


@pytest.mark.parametrize("name", FRAMES)
def test_every_signal_has_range_and_unit(name):
    for s in DB.get_message_by_name(name).signals:
        assert s.minimum is not None and s.maximum is not None and s.unit, s.name


#: max|s1| after 1 s of `simulate --scenario cartesian --rate 10000` (metrics.json) [m/s], and
#: max|lambda - lambda_d| over its last second [N] (docs/interfaces.md, Bus protocol).
S1_10KHZ, LAMBDA_ERR_10KHZ = 4.43e-7, 3.19e-3


def test_quantization_is_far_below_the_accuracy_reached():
    # s1 = e_dot + c e: half a step of q1_dot plus c times half a step of q1, at most 1 % of
    # the s1 band the 10 kHz loop reaches (100x less at 1 kHz); lambda: 1 % of its error.
    c = load_scenario("cartesian").data["surfaces"]["c"]
    assert _signal("q1_dot").scale / 2 + c * _signal("q1").scale / 2 <= 0.011 * S1_10KHZ
    assert _signal("lambda").scale / 2 <= 0.01 * LAMBDA_ERR_10KHZ


@pytest.mark.parametrize("fd", [False, True])
def test_both_layouts_quantize_alike(fd):
    # so that a lockstep run equals simulate whatever bus.fd says
    meas = {"q1": 1.234567890123, "q1_dot": -0.3333333333, "lambda": 6.000000123, "u2": 1.00004}
    assert cc.Codec(fd=fd).quantize_measurement(meas) == cc.Codec().quantize_measurement(meas)


def _signal(name):
    return next(s for m in DB.messages for s in m.signals if s.name == name)


@pytest.mark.parametrize("value, expected", [(1e9, 50.0), (-75.0, -50.0), (float("nan"), 0.0)])
def test_out_of_range_values_are_clamped_and_counted(codec, value, expected):
    got = codec.decode(codec.encode(cc.COMMAND, {"u1": value, "u2": 1.0}, counter=0))
    assert got[1]["u1"] == expected and got[1]["u2"] == 1.0
    assert codec.clamps == {"HIL_CMD.u1": 1}


def test_golden_bytes_of_a_command(codec):
    msg = codec.encode(cc.COMMAND, {"u1": 2.5, "u2": -1.0}, counter=3)
    # bits 24..63 = u1 raw 25000 | (u2 raw -10000 as 20-bit 0xFD8F0) << 20, little endian.
    assert msg.data[2:].hex() == "03a861008ffd"
    assert msg.arbitration_id == 0x100 and not msg.is_extended_id and len(msg.data) == 8


def test_quantize_equals_bus_round_trip(codec):
    meas = {"q1": 1.234567890123, "q1_dot": -0.3333333333, "lambda": 6.000000123}
    via_bus = {}
    for frame in codec.encode_pdu(codec.measurement_pdu, meas, counter=0):
        via_bus.update((codec.decode(frame) or (None, {}))[1])
    assert codec.quantize_measurement(meas) == {k: via_bus[k] for k in meas}
    assert codec.quantize_measurement(meas) != meas
    assert codec.quantize_command({"u1": 2.00004, "u2": 1.0}) == {"u1": 2.0, "u2": 1.0}


def test_measurement_frames_by_needed_names(codec):
    assert codec.data_frames(cc.PLANT, ["q1", "lambda"]) == ("HIL_MEAS",)
    assert codec.data_frames(cc.PLANT, ["q1", "u2"]) == ("HIL_MEAS",)  # u2 echoed by identity
    assert cc.Codec(fd=True).data_frames(cc.PLANT, ["q1", "u2"]) == ("HIL_MEAS_FD",)


@pytest.mark.parametrize("fd, frames", [
    (False, ("HIL_MEAS_EXT", "HIL_MEAS", "HIL_CMD")), (True, ("HIL_MEAS_FD", "HIL_CMD"))])
def test_cycle_frames_per_layout(fd, frames):
    codec = cc.Codec(fd=fd)
    assert codec.cycle_frames() == frames
    assert codec.pdu_frames(codec.measurement_pdu) == frames[:-1]


def test_fd_pdu_is_the_classic_pair_byte_for_byte():
    values = {"q1": -3.2, "q1_dot": 1.1, "lambda": 7.5, "echo_code": 3, "echo_counter": 200}
    ext, head = cc.Codec().encode_pdu("HIL_MEAS", values, counter=9)
    (fd,) = cc.Codec(fd=True).encode_pdu("HIL_MEAS_FD", values, counter=9)
    assert bytes(fd.data)[2:] == bytes(head.data)[2:] + bytes(ext.data) and fd.is_fd


def test_unknown_measurement_name_is_a_config_error(codec):
    with pytest.raises(ConfigError, match="no frame carries"):
        codec.data_frames(cc.PLANT, ["x1"])


def test_unknown_name_error_names_the_dbc_in_use(tmp_path):
    other = tmp_path / "rig.dbc"
    other.write_text(cc.DEFAULT_DBC.read_text())
    with pytest.raises(ConfigError, match=r"^rig\.dbc: PLANT: no frame carries \['x1'\]"):
        Codec(other).data_frames(cc.PLANT, ["x1"])


def test_unknown_frame_is_counted_not_decoded(codec):
    assert codec.decode(can.Message(arbitration_id=0x7FF, data=bytes(8))) is None
    assert codec.rejected()["unknown"] == 1


def test_frame_bits_match_the_can_notes():
    assert frame_bits(8, stuffed=False) == 111 and frame_bits(8) == 135


def test_bus_load_of_a_cycle(codec):
    frames = codec.cycle_frames()
    assert cycle_load(codec, frames, 1000.0, 1_000_000) == pytest.approx(0.405)
    assert cycle_load(codec, frames, 1000.0, 500_000, stuffed=False) == pytest.approx(0.666)


def test_bus_load_of_an_fd_cycle_counts_fd_bits():
    codec = cc.Codec(fd=True)
    frames = codec.cycle_frames()
    # 16 + 8 data bytes: 29-33 bits at 1 Mbit/s, 161-194 + 97-114 bits at 5 Mbit/s
    assert cycle_load(codec, frames, 1000.0, 1_000_000, False, 5_000_000) == pytest.approx(0.1096)
    assert cycle_load(codec, frames, 1000.0, 1_000_000, True, 5_000_000) == pytest.approx(0.1276)


def test_state_names_round_trip(codec):
    assert codec.state_name(cc.PLANT_STATUS, codec.state_code(cc.PLANT_STATUS, "SAFE_ZERO")) \
        == "SAFE_ZERO"


def test_missing_dbc_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot load DBC"):
        Codec(tmp_path / "none.dbc")
