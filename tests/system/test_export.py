"""`smc-hil export`: result.csv as MDF 4 / parquet / csv with units, and the CAN trace as an MF4
bus-logging file that asammdf decodes with the project's DBC into the same values cantools
decodes from trace.blf."""

import csv

import asammdf
import can
import cantools
import numpy as np
import pyarrow.parquet as pq
import pytest
from fixtures_runs import any_run, hil_run, sim_run  # noqa: F401  (fixtures)

from bridge.analysis.export import read_series
from bridge.core.channels import UNKNOWN, channel
from smc_hil import CONFIG_DIR
from smc_hil.cli import main

DBC = CONFIG_DIR / "smc_hil.dbc"
#: Signals compared between asammdf's decoding of bus.mf4 and cantools' decoding of trace.blf.
BUS_SIGNALS = [("HIL_MEAS", "counter"), ("HIL_CMD", "u1"), ("HIL_CMD", "u2"),
               ("HIL_MEAS_EXT", "q1"), ("HIL_MEAS_EXT", "q1_dot"), ("HIL_MEAS", "lambda")]


def export(run, fmt, tmp_path):
    out = tmp_path / fmt
    assert main(["export", str(run), "--format", fmt, "--out", str(out)]) == 0
    return out


def test_every_result_column_has_a_unit_and_meaning(any_run):
    series = read_series(any_run / "result.csv")
    assert [c for c in series if channel(c) == UNKNOWN] == []


def test_result_mf4_channels_equal_result_csv_with_units(any_run, tmp_path):
    series = read_series(any_run / "result.csv")
    with asammdf.MDF(export(any_run, "mf4", tmp_path) / "result.mf4") as mdf:
        got = {n: mdf.get(n) for n in series if n != "time"}
    assert {n: (s.unit, s.comment) for n, s in got.items()} == \
        {n: tuple(channel(n)) for n in got}
    for name, sig in got.items():
        np.testing.assert_array_equal(sig.timestamps, series["time"])
        np.testing.assert_array_equal(sig.samples, series[name], err_msg=name)  # NaN == NaN


def cantools_decoded(trace, frame, signal):
    db = cantools.database.load_file(str(DBC))
    msg = db.get_message_by_name(frame)
    frames = list(can.LogReader(str(trace)))
    t0 = frames[0].timestamp
    rows = [(m.timestamp - t0, msg.decode(bytes(m.data), decode_choices=False)[signal])
            for m in frames if m.arbitration_id == msg.frame_id]
    return np.array(rows).T


@pytest.mark.parametrize("frame, signal", BUS_SIGNALS)
def test_bus_mf4_decodes_with_the_dbc_like_cantools(hil_run, tmp_path, frame, signal):
    with asammdf.MDF(export(hil_run, "mf4", tmp_path) / "bus.mf4") as mdf:
        decoded = mdf.extract_bus_logging({"CAN": [(str(DBC), 0)]})
        sig = decoded.get(f"{frame}.{signal}")
    t, values = cantools_decoded(hil_run / "trace.blf", frame, signal)
    assert sig.unit == cantools.database.load_file(str(DBC)).get_message_by_name(
        frame).get_signal_by_name(signal).unit
    assert len(values) > 100
    np.testing.assert_allclose(sig.timestamps, t, rtol=0, atol=1e-6)  # BLF: 1 us ticks
    np.testing.assert_array_equal(sig.samples, values)


def test_bus_mf4_attaches_the_dbc(hil_run, tmp_path):
    with asammdf.MDF(export(hil_run, "mf4", tmp_path) / "bus.mf4") as mdf:
        data, name, _md5 = mdf.extract_attachment(0)
    assert (name.name if hasattr(name, "name") else str(name)).endswith("smc_hil.dbc")
    assert data == DBC.read_bytes()


def test_simulate_run_has_no_bus_file(sim_run, tmp_path):
    assert sorted(p.name for p in export(sim_run, "mf4", tmp_path).iterdir()) == ["result.mf4"]


def test_parquet_keeps_values_and_units(hil_run, tmp_path):
    out = export(hil_run, "parquet", tmp_path)
    series = read_series(hil_run / "result.csv")
    table = pq.read_table(out / "result.parquet")
    assert table.column_names == list(series)
    for name in series:
        np.testing.assert_array_equal(table.column(name).to_numpy(), series[name])
        assert table.schema.field(name).metadata[b"unit"].decode() == channel(name).unit
    bus = pq.read_table(out / "bus_signals.parquet").to_pydict()
    q1 = [v for f, s, v in zip(bus["frame"], bus["signal"], bus["value"]) if s == "q1"]
    assert q1 == list(cantools_decoded(hil_run / "trace.blf", "HIL_MEAS_EXT", "q1")[1])


def test_csv_has_a_unit_row_and_exact_values(sim_run, tmp_path):
    with (export(sim_run, "csv", tmp_path) / "result.csv").open() as fh:
        rows = list(csv.reader(fh))
    series = read_series(sim_run / "result.csv")
    assert rows[0] == list(series)
    assert rows[1] == [channel(n).unit for n in series]
    np.testing.assert_array_equal(np.array(rows[2:], dtype=float), np.column_stack(list(series.values())))
