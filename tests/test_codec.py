"""The CAN codec: round trip of every frame over its full range, clamping, golden bytes."""

from __future__ import annotations

import cantools
import pytest

from bridge import codec as cc
from bridge.codec import Codec, cycle_load, frame_bits

DB = cantools.database.load_file(str(cc.DEFAULT_DBC))
FRAMES = [m.name for m in DB.messages]


def _payload_signals(name):
    return [s for s in DB.get_message_by_name(name).signals if s.name not in cc.HEADER]


@pytest.mark.parametrize("name", FRAMES)
@pytest.mark.parametrize("where", ["minimum", "maximum", "middle"])
def test_round_trip_over_full_range(codec, name, where):
    values = {}
    for s in _payload_signals(name):
        v = {"minimum": s.minimum, "maximum": s.maximum}.get(where, (s.minimum + s.maximum) / 3)
        values[s.name] = round(v / s.scale) * s.scale  # a representable value
    got = codec.decode(codec.encode(name, values))
    assert got is not None and got[0] == name
    for key, value in values.items():
        assert got[1][key] == pytest.approx(value, abs=DB.get_message_by_name(name)
                                            .get_signal_by_name(key).scale / 2)
    assert not codec.clamps


@pytest.mark.parametrize("name", FRAMES)
def test_every_signal_has_range_and_unit(name):
    for s in DB.get_message_by_name(name).signals:
        assert s.minimum is not None and s.maximum is not None and s.unit, s.name


def test_resolution_of_states_is_fine_enough():
    # The paper's s1 after 1 s is ~1e-6 m/s: q1 and q1_dot must resolve far below that.
    for name in ("q1", "q1_dot"):
        assert _signal(name).scale <= 1e-8
    assert _signal("lambda").scale <= 1e-7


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
    for frame in codec.data_frames(cc.PLANT, meas):
        via_bus.update(codec.decode(codec.encode(frame, meas, counter=0))[1])
    assert codec.quantize_measurement(meas) == {k: via_bus[k] for k in meas}
    assert codec.quantize_measurement(meas) != meas
    assert codec.quantize_command({"u1": 2.00004, "u2": 1.0}) == {"u1": 2.0, "u2": 1.0}


def test_measurement_frames_by_needed_names(codec):
    assert codec.data_frames(cc.PLANT, ["q1", "lambda"]) == ("HIL_MEAS_POS", "HIL_MEAS_FORCE")
    assert "HIL_MEAS_APPLIED" in codec.data_frames(cc.PLANT, ["q1", "u2"])


def test_unknown_measurement_name_is_a_config_error(codec):
    from smc_hil.errors import ConfigError
    with pytest.raises(ConfigError, match="no frame carries"):
        codec.data_frames(cc.PLANT, ["x1"])


def test_unknown_name_error_names_the_dbc_in_use(tmp_path):
    from smc_hil.errors import ConfigError
    other = tmp_path / "rig.dbc"
    other.write_text(cc.DEFAULT_DBC.read_text())
    with pytest.raises(ConfigError, match=r"^rig\.dbc: PLANT: no frame carries \['x1'\]"):
        Codec(other).data_frames(cc.PLANT, ["x1"])


def test_unknown_frame_is_counted_not_decoded(codec):
    import can
    assert codec.decode(can.Message(arbitration_id=0x7FF, data=bytes(8))) is None
    assert codec.rejected()["unknown"] == 1


def test_frame_bits_match_the_can_notes():
    assert frame_bits(8, stuffed=False) == 111 and frame_bits(8) == 135


def test_bus_load_of_a_cycle(codec):
    frames = [cc.SYNC, cc.COMMAND, "HIL_MEAS_POS", "HIL_MEAS_VEL", "HIL_MEAS_FORCE"]
    assert cycle_load(codec, frames, 1000.0, 1_000_000) == pytest.approx(0.665)
    assert cycle_load(codec, frames, 1000.0, 500_000, stuffed=False) == pytest.approx(1.094)


def test_state_names_round_trip(codec):
    assert codec.state_name(cc.PLANT_STATUS, codec.state_code(cc.PLANT_STATUS, "SAFE_ZERO")) \
        == "SAFE_ZERO"


def test_missing_dbc_is_a_config_error(tmp_path):
    from smc_hil.errors import ConfigError
    with pytest.raises(ConfigError, match="cannot load DBC"):
        Codec(tmp_path / "none.dbc")
