"""Guided task sizing of the sweep (bridge/sweep/engine.py guided_bounds): tasks shrink from the
first to the last, so the tail (one worker still running, the others idle) is about the
smallest task, and the count of tasks stays low."""

import pytest

from bridge.sweep.engine import guided_bounds


def _sizes(cost, workers, split=2, min_s=0.1, max_s=5.0):
    bounds = guided_bounds(cost, workers, split, min_s, max_s)
    return bounds, [sum(cost[a:b]) for a, b in bounds]


def test_the_bounds_cover_every_run_once_in_order():
    bounds, _ = _sizes([0.05] * 200, 2)
    assert bounds[0][0] == 0 and bounds[-1][1] == 200
    assert all(b == a for (_, b), (a, _) in zip(bounds, bounds[1:]))


def test_tasks_shrink_to_the_smallest_allowed():
    _, sizes = _sizes([0.05] * 200, 2)          # 10 s of runs on 2 workers
    assert sizes[0] == pytest.approx(2.5)     # a quarter of the 10 s: 1 / (split x workers)
    assert all(a >= b - 1e-12 for a, b in zip(sizes, sizes[1:]))
    assert min(sizes[:-1]) >= 0.1 - 1e-12     # the last one holds what is left
    assert len(sizes) <= 16                    # against 20 of equal 0.5 s tasks


def test_no_task_exceeds_max_task_s():
    _, sizes = _sizes([0.05] * 10_000, 2)     # 500 s of runs
    assert max(sizes) == pytest.approx(5.0)


@pytest.mark.parametrize("workers", [1, 2, 8])
def test_every_worker_gets_a_first_task_of_its_share(workers):
    cost = [0.05] * 400                        # 20 s
    _, sizes = _sizes(cost, workers)
    assert len(sizes) >= workers * 2
    assert sizes[0] == pytest.approx(min(20.0 / (2 * workers), 5.0))


def test_a_run_longer_than_the_target_is_a_task_of_its_own():
    bounds, _ = _sizes([0.01, 9.0, 0.01, 0.01], 2, min_s=0.1, max_s=1.0)
    assert bounds[0] == (0, 2) and (1, 2) not in bounds  # the long run closes its task
    assert bounds[-1][1] == 4


def test_no_runs_no_tasks():
    assert guided_bounds([], 2, 2, 0.1, 5.0) == []
