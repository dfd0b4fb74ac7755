"""The cycle engine's accounting: every cycle is on time, late or skipped, exactly once; injected
stalls are reported exactly; whole missed periods are skipped, never caught up in a burst.
Driven by a virtual clock (the engine's own ``time`` module replaced), so nothing here depends
on how loaded the machine is."""

from __future__ import annotations

import gc
import types

import pytest

from bridge.core import cycle_engine as ce

PERIOD_NS = 1_000_000
SPIN_NS = 200_000


class VirtualClock:
    """perf_counter_ns and sleep on a virtual time line; ``stall_ns`` is added once to the next
    sleep (a machine stall while the loop sleeps)."""

    def __init__(self) -> None:
        self.now_ns = 0
        self.stall_ns = 0

    def perf_counter_ns(self) -> int:
        self.now_ns += 1_000  # every clock read costs 1 us: spinning advances time
        return self.now_ns

    def sleep(self, seconds: float) -> None:
        self.now_ns += round(seconds * 1e9) + self.stall_ns
        self.stall_ns = 0


@pytest.fixture
def clock(monkeypatch) -> VirtualClock:
    c = VirtualClock()
    monkeypatch.setattr(ce, "time", types.SimpleNamespace(perf_counter_ns=c.perf_counter_ns,
                                                          sleep=c.sleep))
    return c


def run_cycles(clock: VirtualClock, n: int, stalls: dict[int, int]) -> tuple[ce.CycleEngine, list[int]]:
    """Run the plant's loop shape for n cycles; ``stalls`` = {cycle: stall [ns] before its wait}.
    Returns the engine and the cycles that ran (woke)."""
    engine = ce.CycleEngine(PERIOD_NS / 1e9, SPIN_NS / 1e9, late_after_s=100e-6, capacity=n)
    engine.start(start_ns=1_000_000)
    ran, k = [], 0
    try:
        while k < n:
            clock.stall_ns = stalls.get(k, 0)
            skipped = engine.wait(k)
            ran.append(k)
            k += 1 + min(skipped, n - k - 1)
    finally:
        engine.stop()
    return engine, ran


def test_no_stall_every_cycle_on_time(clock):
    engine, ran = run_cycles(clock, 200, {})
    assert (engine.on_time, engine.late, engine.skipped) == (200, 0, 0)
    assert ran == list(range(200))
    assert engine.lateness_ns().max() < 100_000


def test_injected_stalls_are_reported_exactly(clock):
    # 0.5 period late (late, runs), 3.5 periods (late + 3 skipped), 1.2 periods (late + 1 skipped)
    stalls = {20: 500_000, 50: 3_500_000, 90: 1_200_000}
    engine, ran = run_cycles(clock, 200, stalls)
    assert (engine.late, engine.skipped) == (3, 4)
    assert engine.on_time + engine.late == len(ran)            # every cycle that ran, once
    assert len(ran) + engine.skipped == 200                    # every cycle accounted
    assert [k for k in range(200) if k not in ran] == [51, 52, 53, 91]  # skipped, not burst
    assert engine.missed == 7 and engine.stats()["deadline_misses"] == 7


def test_after_a_stall_the_next_cycle_keeps_its_absolute_deadline(clock):
    engine, ran = run_cycles(clock, 60, {50: 3_500_000})
    # the cycle after the skip wakes on its own deadline, not one period after the stall
    i = ran.index(54)
    assert engine.lateness_ns()[i] < 100_000


def test_collector_is_off_in_the_loop_and_back_after(clock):
    assert gc.isenabled()
    engine = ce.CycleEngine(1e-3, 2e-4, 1e-4, 10)
    engine.start()
    assert not gc.isenabled() and gc.get_freeze_count() > 0
    engine.stop()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_row_ring_writes_in_the_slack_and_keeps_every_row(tmp_path):
    ring = ce.RowRing(tmp_path / "rows.csv", ["k", "x", "y"], capacity=8)
    for k in range(5):
        ring.row({"k": k, "x": k / 10})
    assert (tmp_path / "rows.csv").read_text() == "k,x,y\n"  # stored, not written, in the cycle
    assert ring.drain(3) == 3
    ring.close()
    lines = (tmp_path / "rows.csv").read_text().splitlines()
    assert lines == ["k,x,y"] + [f"{float(k)!r},{k / 10!r}," for k in range(5)]


def test_a_row_in_column_order_is_written_as_the_same_row_by_name(tmp_path):
    by_name = ce.RowRing(tmp_path / "by_name.csv", ["k", "x", "y"], capacity=2)
    in_order = ce.RowRing(tmp_path / "in_order.csv", ["k", "x", "y"], capacity=2)
    for k in range(5):  # wraps the ring: overwritten rows are counted alike
        by_name.row({"k": k, "x": k / 10})
        in_order.row_values([k, k / 10, None])
    by_name.close(), in_order.close()
    assert in_order.overwritten == by_name.overwritten == 3
    assert (tmp_path / "in_order.csv").read_text() == (tmp_path / "by_name.csv").read_text()
    assert (tmp_path / "in_order.csv").read_text().splitlines()[1:] == ["3.0,0.3,", "4.0,0.4,"]


def test_row_ring_counts_rows_it_had_to_overwrite(tmp_path):
    ring = ce.RowRing(tmp_path / "rows.csv", ["k"], capacity=4)
    for k in range(6):
        ring.row({"k": k})
    ring.close()
    assert ring.overwritten == 2
    assert (tmp_path / "rows.csv").read_text().splitlines()[1:] == ["2.0", "3.0", "4.0", "5.0"]


def test_settings_fall_back_with_an_event(monkeypatch):
    monkeypatch.setattr(ce, "set_realtime_priority", lambda p: False)
    monkeypatch.setattr(ce, "_mlockall", lambda: False)
    events = []
    done = ce.apply_settings(ce.RealtimeSettings(priority=10, lock_memory=True),
                             lambda kind, **d: events.append((kind, d["setting"])))
    assert done["sched_fifo"] is False and done["mlockall"] is False
    assert ("realtime_fallback", "sched_fifo") in events
    assert ("realtime_fallback", "mlockall") in events


@pytest.mark.parametrize(("period_s", "spin_s", "spin_ns"), [
    (1e-3, 2e-4, 200_000),  # 1 kHz: the configured spin
    (5e-4, 2e-4, 125_000),  # 2 kHz: a quarter of the period
    (2e-4, 2e-4, 50_000),  # 5 kHz: the same spin would be the whole period
    (2e-4, 0.0, 0),
])
def test_the_spin_is_at_most_a_quarter_of_the_period(period_s, spin_s, spin_ns):
    assert ce.CycleEngine(period_s, spin_s, 1e-4, 1).spin_ns == spin_ns == min(
        round(spin_s * 1e9), round(ce.MAX_SPIN_FRACTION * period_s * 1e9))


def _reference_line(values: list[float]) -> str:
    """A row as RowRing wrote it before the one-format-per-row drain."""
    return ",".join(["" if v != v else repr(v) for v in values]) + "\r\n"


@pytest.mark.parametrize("drains", [[3, 2, 4, 1], [4, 0, 4, 2], [1] * 10])
def test_a_drain_writes_each_value_by_its_repr_and_nan_empty_across_the_wrap(tmp_path, drains):
    values = [[k, -k / 7, float("nan"), 1e-300 * k, float("inf"), -0.0] for k in range(10)]
    ring = ce.RowRing(tmp_path / "rows.csv", list("abcdef"), capacity=4)
    rows = iter(values)
    for n in drains:  # store n rows (at most the ring's 4: it wraps, nothing lost), write them
        for _ in range(n):
            ring.row_values(next(rows))
        assert ring.drain() == n
    ring.close()
    text = (tmp_path / "rows.csv").read_bytes().decode()
    assert text == "a,b,c,d,e,f\r\n" + "".join(_reference_line([float(v) for v in row])
                                                for row in values)
