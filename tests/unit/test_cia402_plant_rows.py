"""plant.csv of the simulated CiA 402 cell (``sim_process.PlantRows``): written a poll at a time,
never in a burst; the text is RowLog's; flushed to disk every ``flush_rows`` rows and at close."""

from __future__ import annotations

from bridge.core.lifecycle import RowLog
from bridge.protocols.cia402.sim_process import PlantRows


def _rows(n: int) -> list[dict[str, float]]:
    return [{"k": k, "t": k * 1e-3, "q1": 0.1 * k / 3, "u1_applied": -k / 7} for k in range(n)]


def test_each_drain_writes_the_rows_handled_since_the_last_one(tmp_path):
    rows, plant = [], PlantRows(tmp_path / "plant.csv")
    for row in _rows(5):
        rows.append(row)
        plant.drain(rows)
        assert plant.written == len(rows)  # one row a poll: nothing left for a burst later


def test_rows_reach_the_disk_every_flush_rows_rows_and_at_close(tmp_path):
    path, rows = tmp_path / "plant.csv", _rows(10)
    plant = PlantRows(path, flush_rows=4)
    plant.drain(rows[:4])
    assert path.read_text().count("\n") == 1 + 4  # header and 4 rows, read by another handle
    plant.drain(rows[:7])
    assert path.read_text().count("\n") == 1 + 4  # 3 rows since the flush: in the buffer
    plant.drain(rows[:9])
    assert path.read_text().count("\n") == 1 + 9  # 5 rows since the flush: all written
    plant.close(rows)
    assert path.read_text().count("\n") == 1 + 10


def test_the_text_is_rowlogs(tmp_path):
    rows = _rows(7)
    reference = RowLog(tmp_path / "ref.csv", list(rows[0]))
    for row in rows:
        reference.row(row)
    reference.close()
    plant = PlantRows(tmp_path / "plant.csv", flush_rows=3)
    for n in (1, 2, 5, 7):
        plant.drain(rows[:n])
    plant.close(rows)
    assert (tmp_path / "plant.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
