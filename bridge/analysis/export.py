"""``smc-hil export DIR --format mf4|parquet|csv``: a run's results for MDF viewers and data tools.

From a ``simulate`` or ``hil`` run folder it writes into ``DIR/export/`` (or ``--out``):

- ``mf4``: ``result.mf4``, the time series of result.csv as ASAM MDF 4 (one channel group, master
  = ``time`` [s], every channel with its unit and meaning from :mod:`bridge.core.channels`), and, when
  the run has a CAN trace, ``bus.mf4``: every data frame of ``trace.blf``/``trace.asc`` as an MDF 4
  bus-logging file (a ``CAN_DataFrame`` channel group with bus-event flags, the layout python-can's
  MF4Writer and asammdf use) with the run's DBC attached, so asammdf (``MDF.extract_bus_logging``)
  or CANape decode it into physical signals;
- ``parquet``: ``result.parquet`` (unit and meaning as field metadata) and ``bus_signals.parquet``
  (the trace decoded with the DBC by cantools, one row per signal sample);
- ``csv``: ``result.csv`` with a second header row of units, and ``bus_signals.csv``.
Values are written bit-exact (float64).
"""

from __future__ import annotations

import argparse
import csv
import json
from datetime import UTC, datetime
from hashlib import md5
from pathlib import Path

import numpy as np

from bridge.core.channels import channel
from smc_hil import CONFIG_DIR
from smc_hil.errors import UserError
from smc_hil.paths import prepare_out_dir

FORMATS = ("mf4", "parquet", "csv")
TRACE_NAMES = ("trace.blf", "trace.asc")
#: Columns of the decoded bus signals (parquet/csv).
BUS_COLUMNS = ("time", "frame_id", "frame", "signal", "value", "unit")


# -- reading a run ---------------------------------------------------------------------------
def run_dir(path: str | Path) -> Path:
    """The run folder ``path``, checked: a directory holding result.csv (else UserError)."""
    d = Path(path)
    if not d.is_dir():
        raise UserError(f"{d}: not a run folder (no such directory)")
    if not (d / "result.csv").is_file():
        raise UserError(f"{d}: no result.csv (expected the --out folder of simulate or hil)")
    return d


def read_series(path: Path) -> dict[str, np.ndarray]:
    """result.csv as column name -> float64 array (exact: it holds 17 significant digits)."""
    with path.open(newline="") as fh:
        header = next(csv.reader(fh), None)
    if not header:
        raise UserError(f"{path}: empty file (expected a header line of column names)")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=float)
    data = data.reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def trace_path(d: Path) -> Path | None:
    """The run's CAN trace, if it has one (simulate runs have none)."""
    return next((d / n for n in TRACE_NAMES if (d / n).is_file()), None)


def dbc_path(d: Path) -> Path:
    """The DBC the run used (hil_config ``bus.dbc``; default hil_configs/smc_hil.dbc)."""
    metrics = d / "metrics.json"
    name = "smc_hil.dbc"
    if metrics.is_file():
        name = json.loads(metrics.read_text()).get("dbc", name)
    return CONFIG_DIR / name


def read_frames(trace: Path) -> list:
    """The data frames of a trace (python-can), oldest first."""
    import can
    with can.LogReader(str(trace)) as reader:
        return [m for m in reader if not (m.is_error_frame or m.is_remote_frame)]


# -- MF4 -------------------------------------------------------------------------------------
def series_mdf(series: dict[str, np.ndarray], comment: str = ""):
    """An asammdf MDF 4.10 with one channel group: every column but ``time`` over ``time``."""
    from asammdf import MDF, Signal
    t = series["time"]
    mdf = MDF(version="4.10")
    signals = [Signal(samples=v, timestamps=t, name=n, unit=channel(n).unit,
                      comment=channel(n).comment) for n, v in series.items() if n != "time"]
    mdf.append(signals, comment=comment or "smc-hil result.csv")
    return mdf


def bus_mdf(frames: list, dbc: Path):
    """An asammdf MDF 4.10 bus-logging file of CAN data frames with ``dbc`` attached."""
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS
    from can.io.mf4 import STD_DTYPE  # the CAN_DataFrame record asammdf decodes
    from can.util import channel2int, len2dlc

    t0 = frames[0].timestamp if frames else 0.0
    rec = np.zeros(len(frames), dtype=STD_DTYPE)
    f = "CAN_DataFrame."
    for name, value in (("BusChannel", lambda m: channel2int(m.channel) or 0),
                        ("ID", lambda m: m.arbitration_id), ("IDE", lambda m: m.is_extended_id),
                        ("Dir", lambda m: not m.is_rx), ("DataLength", lambda m: len(m.data)),
                        ("DLC", lambda m: len2dlc(len(m.data)) if m.is_fd else m.dlc),
                        ("EDL", lambda m: m.is_fd), ("BRS", lambda m: m.bitrate_switch),
                        ("ESI", lambda m: m.error_state_indicator)):
        rec[f + name] = [int(value(m)) for m in frames]
    for r, m in zip(rec[f + "DataBytes"], frames):
        r[: len(m.data)] = np.frombuffer(bytes(m.data), dtype=np.uint8)
    data = dbc.read_bytes()
    mdf = MDF(version="4.10")
    mdf.header.start_time = datetime.fromtimestamp(t0, UTC)
    mdf.append(Signal(name="CAN_DataFrame", samples=rec,
                      timestamps=np.array([m.timestamp - t0 for m in frames]),
                      attachment=(data, dbc.name, md5(data).digest()),
                      source=SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)),
               comment="smc-hil CAN trace")
    return mdf


# -- decoded bus signals (parquet/csv) --------------------------------------------------------
def bus_signals(frames: list, dbc: Path) -> dict[str, list]:
    """Every signal of every frame the DBC knows, decoded by cantools: columns BUS_COLUMNS,
    ``time`` [s] from the first frame."""
    import cantools
    db = cantools.database.load_file(str(dbc))
    by_id = {m.frame_id: m for m in db.messages}
    cols: dict[str, list] = {c: [] for c in BUS_COLUMNS}
    t0 = frames[0].timestamp if frames else 0.0
    for m in frames:
        msg = by_id.get(m.arbitration_id)
        if msg is None or len(m.data) != msg.length:
            continue  # not a frame of this DBC (CANopen, foreign nodes)
        for sig in msg.signals:
            value = msg.decode(bytes(m.data), decode_choices=False)[sig.name]
            for c, v in zip(BUS_COLUMNS, (m.timestamp - t0, msg.frame_id, msg.name, sig.name,
                                          float(value), sig.unit or "")):
                cols[c].append(v)
    return cols


def _arrow_table(columns: dict[str, object], units: dict[str, tuple[str, str]]):
    import pyarrow as pa
    fields = [pa.field(n, pa.array(v).type, metadata={"unit": units[n][0], "comment": units[n][1]}
                       if n in units else None) for n, v in columns.items()]
    return pa.table({n: pa.array(v) for n, v in columns.items()}, schema=pa.schema(fields))


def write_parquet(out: Path, series: dict, bus: dict | None) -> list[Path]:
    import pyarrow.parquet as pq
    paths = [out / "result.parquet"]
    pq.write_table(_arrow_table(series, {n: channel(n) for n in series}), paths[0])
    if bus is not None:
        paths.append(out / "bus_signals.parquet")
        pq.write_table(_arrow_table(bus, {}), paths[1])
    return paths


def write_csv(out: Path, series: dict, bus: dict | None) -> list[Path]:
    paths = [out / "result.csv"]
    with paths[0].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(series)
        w.writerow(channel(n).unit for n in series)
        w.writerows(zip(*(map(repr, v.tolist()) for v in series.values())))
    if bus is not None:
        paths.append(out / "bus_signals.csv")
        with paths[1].open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(bus)
            w.writerows(zip(*bus.values()))
    return paths


def export(d: Path, fmt: str, out: Path) -> list[Path]:
    """Write the run ``d`` in format ``fmt`` into ``out``; return the files written."""
    series = read_series(d / "result.csv")
    trace = trace_path(d)
    frames = read_frames(trace) if trace else None
    if fmt == "mf4":
        paths = [out / "result.mf4"]
        series_mdf(series, f"smc-hil run {d.resolve()}").save(paths[0], overwrite=True)
        if frames is not None:
            paths.append(out / "bus.mf4")
            bus_mdf(frames, dbc_path(d)).save(paths[1], overwrite=True)
        return paths
    bus = bus_signals(frames, dbc_path(d)) if frames is not None else None
    return (write_parquet if fmt == "parquet" else write_csv)(out, series, bus)


# -- command line ----------------------------------------------------------------------------
EPILOG = """\
examples:
  smc-hil export runs/demo --format mf4        # runs/demo/export/result.mf4 and bus.mf4
  smc-hil export runs/sim --format parquet --out /tmp/sim
  python -c "import asammdf; m = asammdf.MDF('runs/demo/export/bus.mf4'); \\
      print(m.extract_bus_logging({'CAN': [('hil_configs/smc_hil.dbc', 0)]}).channels_db.keys())"
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("dir", metavar="DIR", help="a run folder (--out of simulate or hil)")
    parser.add_argument("--format", default="mf4", help="mf4 | parquet | csv (default mf4)")
    parser.add_argument("--out", metavar="OUT", help="output folder (default DIR/export)")


def run(args: argparse.Namespace) -> int:
    if args.format not in FORMATS:
        raise UserError(f"--format: value {args.format!r} is not allowed "
                        f"(allowed: {', '.join(FORMATS)})")
    d = run_dir(args.dir)
    out = prepare_out_dir(args.out or d / "export")
    paths = export(d, args.format, out)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
