"""How often the sweep's client gathers finished tasks (bridge/sweep/engine.py _Pause): while
more tasks are left than workers it waits collect_interval_s after each look, so that tasks
finishing meanwhile share one gather; with no more tasks left than workers it looks at once,
so the sweep's end is not delayed."""

import pytest

from bridge.sweep import engine
from bridge.sweep.spec import ENGINE_DEFAULTS
from smc_hil.config import load_toml


class _Queue:
    """The one as_completed method the pause reads: futures not yet returned."""

    def __init__(self, left: int) -> None:
        self.left = left

    def count(self) -> int:
        return self.left


@pytest.fixture
def slept(monkeypatch) -> list[float]:
    calls: list[float] = []
    monkeypatch.setattr(engine.time, "sleep", calls.append)
    return calls


@pytest.mark.parametrize("left", [3, 50])
def test_the_client_waits_while_tasks_are_queued(slept, left):
    engine._Pause(0.05, workers=2)(_Queue(left))
    assert slept == [0.05]


@pytest.mark.parametrize("left", [0, 1, 2])
def test_the_last_tasks_are_gathered_at_once(slept, left):
    engine._Pause(0.05, workers=2)(_Queue(left))
    assert slept == []


def test_an_interval_of_zero_never_waits(slept):
    engine._Pause(0.0, workers=1)(_Queue(100))
    assert slept == []


def test_the_shipped_interval_is_shorter_than_the_smallest_task():
    # with more tasks left than workers one has not started: it ends after the pause
    eng = load_toml(ENGINE_DEFAULTS)["engine"]
    assert 0 < eng["collect_interval_s"] <= eng["task_overhead_s"] / eng["max_overhead"]
