"""The master's measurement from the last TPDO values (bridge/protocols/cia402/master.py): every
source of ``schema.SOURCES``, read by the readers bound once at construction, equals the
scaling of :mod:`bridge.protocols.cia402.scaling` applied to the same raw values, bit for bit
(issue 21: the per-SYNC dicts were cut, the numbers must not move). No bus: the values are
put where the TPDO sinks put them."""

from __future__ import annotations

import canopen
import pytest

from bridge.config.run_config import RunConfig
from bridge.protocols.cia402.master import Cia402Link
from bridge.protocols.cia402.scaling import Allocation, AxisScaling
from bridge.protocols.cia402.schema import SOURCES
from tests.cia402_helpers import hil_cfg

#: Raw TPDO values per drive: 0x6064 position [inc], 0x606C velocity [units], 0x6077 torque [per mille].
RAW = {"x": {0x6064: 123_456_789, 0x606C: -987_654, 0x6077: 417},
       "y": {0x6064: -24_691_357, 0x606C: 197_531, 0x6077: -83}}
SENSOR_COUNTS = -12_345


@pytest.fixture
def link():
    # every source under its own name; a direction of -1 and a gear on y: nothing cancels
    overrides = ["cia402.drives.y.direction=-1", "cia402.drives.y.gear_ratio=3.5",
                 "cia402.sensor.direction=-1"]
    cfg = hil_cfg(overrides)
    cfg["cia402"]["measurements"] = {source.replace(".", "_"): source for source in SOURCES}
    settings = RunConfig.of(cfg).protocol_settings
    network = canopen.Network()  # no bus: only the dictionaries and the readers are used
    made = Cia402Link(network, settings)
    for name, values in RAW.items():
        made.drives[name].node.tpdo_values.update(values)
    made.sensor.store((SENSOR_COUNTS,))
    return made


def expected(link: Cia402Link) -> dict[str, float]:
    """Each source from the raw values by the scaling methods themselves."""
    out = {}
    for name, drive in link.drives.items():
        s: AxisScaling = drive.scaling
        out[f"{name}.position"] = s.counts_to_position(RAW[name][0x6064])
        out[f"{name}.velocity"] = s.units_to_velocity(RAW[name][0x606C])
        out[f"{name}.torque"] = s.permille_to_force(RAW[name][0x6077])
    out["sensor.force"] = link.sensor.scaling.counts_to_force(SENSOR_COUNTS)
    alloc: Allocation = link.allocation
    u = alloc.inputs({"x": out["x.torque"], "y": out["y.torque"]})
    out["allocation.u1"], out["allocation.u2"] = u["u1"], u["u2"]
    return out


@pytest.mark.parametrize("source", SOURCES)
def test_each_source_is_its_scaling_of_the_last_tpdo(link, source):
    assert link.measurement()[source.replace(".", "_")] == expected(link)[source]


def test_the_readers_follow_new_tpdo_values(link):
    """Bound once, read every SYNC: a new TPDO value shows in the next measurement."""
    first = link.measurement()["x_position"]
    link.drives["x"].node.tpdo_values[0x6064] += 1000
    assert link.measurement()["x_position"] == pytest.approx(first + 1000 * link.drives["x"].scaling.m_per_count,
                                                             rel=1e-12)


def test_an_unknown_source_fails_at_construction():
    cfg = hil_cfg()
    cfg["cia402"]["measurements"] = {"q1": "z.position"}
    with pytest.raises(KeyError, match="z"):
        Cia402Link(canopen.Network(), RunConfig.of(cfg).protocol_settings)
