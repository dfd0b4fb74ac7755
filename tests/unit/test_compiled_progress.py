"""The progress bar of the compiled loop (bridge/sim/compiled_loop.py): the C call runs in a
thread of its own and the bar follows the rows it has written. The C call is replaced here by
one that writes the time column in two halves and waits in between, so that what the bar saw
mid-run is known without any clock."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from bridge.config.scenario import load_scenario
from bridge.sim import compiled_loop
from bridge.sim.compiled_loop import CompiledLoop, rows_written

#: Seconds a test waits for the other thread before it fails (a hang is a failure, not a pass).
PATIENCE_S = 20.0


@pytest.mark.parametrize("written", [0, 1, 7, 9, 10])
def test_rows_written_counts_the_leading_written_entries(written):
    times = np.full(10, np.nan)
    times[:written] = np.arange(written) * 1e-3
    assert rows_written(times) == written


def test_rows_written_of_an_empty_column_is_zero():
    assert rows_written(np.array([])) == 0


class RecordingBar:
    """A tqdm stand-in: its position after each update; ``seen(n)`` fires at position n."""

    def __init__(self, total: int, watch: int) -> None:
        self.total, self.n, self.positions = total, 0, []
        self.watch, self.seen = watch, threading.Event()

    def update(self, by: int) -> None:
        self.n += by
        self.positions.append(self.n)
        if self.n == self.watch:
            self.seen.set()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class HalfThenWait:
    """The C call, in two halves: rows [0, half) written, then it waits until the bar has
    shown ``half`` rows, then the rest (the series' block is the one ``run`` allocated)."""

    def __init__(self, bar: RecordingBar, half: int) -> None:
        self.bar, self.half, self.thread = bar, half, None

    def __call__(self, loop: CompiledLoop, spec) -> int:
        self.thread = threading.current_thread()
        times, rows = loop.series["time"], loop.steps + 1
        times[: self.half] = np.arange(self.half) * loop.dt
        assert self.bar.seen.wait(PATIENCE_S), "the bar never showed the rows written"
        times[self.half:] = np.arange(self.half, rows) * loop.dt
        return rows


@pytest.fixture
def loop_and_bar(monkeypatch):
    loop = CompiledLoop(load_scenario("cartesian", ["scenario.duration_s=0.01"]), None)
    half = (loop.steps + 1) // 2
    bar = RecordingBar(loop.steps + 1, watch=half)
    monkeypatch.setattr(compiled_loop, "progress_bar", lambda total, enabled: bar)
    call = HalfThenWait(bar, half)
    monkeypatch.setattr(CompiledLoop, "_call", lambda self, spec: call(self, spec))
    return loop, bar, call


def test_the_bar_follows_the_rows_while_the_c_call_runs_in_its_own_thread(loop_and_bar):
    loop, bar, call = loop_and_bar
    loop.run(progress=True)
    assert call.thread is not threading.current_thread()
    assert bar.watch in bar.positions                  # shown mid-run, before the second half
    assert bar.positions[-1] == bar.total == loop.n == loop.steps + 1
    assert bar.positions == sorted(bar.positions)


def test_without_a_bar_the_c_call_runs_in_the_callers_thread(loop_and_bar):
    loop, bar, call = loop_and_bar
    bar.seen.set()                                     # nobody watches: do not wait
    loop.run(progress=False)
    assert call.thread is threading.current_thread()
    assert bar.positions == [] and loop.n == loop.steps + 1


def test_ctrl_c_during_the_run_waits_for_the_c_call_and_keeps_its_rows(loop_and_bar):
    loop, bar, call = loop_and_bar
    first_update = bar.update

    def interrupted(by: int) -> None:
        first_update(by)
        if bar.seen.is_set():
            raise KeyboardInterrupt
    bar.update = interrupted
    with pytest.raises(KeyboardInterrupt):
        loop.run(progress=True)
    assert loop.n == loop.steps + 1                    # the C call ended; every row is kept
