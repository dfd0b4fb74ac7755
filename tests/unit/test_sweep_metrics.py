"""The sweep's convergence figures (bridge/sweep/runner.py) against their definitions written
with masks over the whole series: reaching time, chattering over the last second, divergence."""

import numpy as np
import pytest

from bridge.analysis.results import SETTLE_S, _max_abs
from bridge.sweep import runner

CRITERIA = {"divergence_abs": 1.0}


def _series(seed: int, n: int = 3001, dt: float = 1e-3) -> dict[str, np.ndarray]:
    """A robot run's columns: sliding outputs that settle at a random sample, commands that
    chatter, a position inside +-1 m, and a few NaN (a diverged FMU's outputs)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    settle = rng.integers(0, n)
    s1 = np.where(np.arange(n) < settle, rng.normal(0, 1, n), rng.normal(0, 1e-4, n))
    s2 = np.where(np.arange(n) < settle // 2, rng.normal(0, 1, n), rng.normal(0, 1e-4, n))
    s1[rng.integers(0, n, 3)] = np.nan
    return {"time": t, "s1": s1, "s2": s2, "u1": rng.normal(0, 1, n).cumsum(),
            "u2": np.sign(rng.normal(0, 1, n)), "q1": rng.uniform(-0.9, 0.9, n)}


def _reaching_reference(series, tolerances):
    t = series["time"]
    bad = np.zeros(t.size, dtype=bool)
    for name, tol in zip(("s1", "s2"), tolerances):
        bad |= ~(np.abs(series[name]) <= tol)
    if not t.size or bad[-1]:
        return None
    outside = np.flatnonzero(bad)
    return float(t[outside[-1] + 1]) if outside.size else float(t[0])


def _chattering_reference(series, u):
    t = series["time"]
    last = t >= t[-1] - SETTLE_S
    span = float(t[last][-1] - t[last][0])
    return float(np.sum(np.abs(np.diff(series[u][last])))) / span


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("tol", [1e-3, 10.0])
def test_reaching_time_equals_its_definition(seed, tol):
    series = _series(seed)
    assert runner.reaching_time(series, [tol, tol]) == _reaching_reference(series, [tol, tol])


def test_reaching_time_of_a_run_that_never_left_is_its_first_sample():
    series = {k: np.zeros(5) if k != "time" else np.arange(5.0) for k in ("time", "s1", "s2")}
    assert runner.reaching_time(series, [1e-3, 1e-3]) == 0.0


def test_reaching_time_of_a_run_outside_at_the_end_is_none():
    series = _series(0)
    series["s2"][-1] = 1.0
    assert runner.reaching_time(series, [1e-2, 1e-2]) is None


@pytest.mark.parametrize("seed", range(4))
def test_chattering_equals_its_definition(seed):
    series = _series(seed)
    got = runner.chattering(series)
    for u in ("u1", "u2"):
        assert got[f"chattering_{u}_N_per_s"] == _chattering_reference(series, u)
    assert got["chattering_N_per_s"] == max(got["chattering_u1_N_per_s"], got["chattering_u2_N_per_s"])


def test_chattering_of_one_sample_is_none():
    one = {k: np.ones(1) for k in ("time", "u1", "u2")}
    assert runner.chattering(one)["chattering_N_per_s"] is None


@pytest.mark.parametrize("n", [0, 1, 1000, 1001, 3001])
def test_the_last_window_is_the_masks_first_index(n):
    t = np.arange(n) * 1e-3
    i = runner.last_window(t, SETTLE_S)
    assert i == (int(np.argmax(t >= t[-1] - SETTLE_S)) if n else 0)


def test_a_run_inside_the_limit_has_not_diverged():
    runner.check_divergence(_series(1), CRITERIA)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -2.0])
def test_divergence_names_the_first_sample_outside(bad):
    series = _series(2)
    series["q1"][[700, 900]] = bad
    with pytest.raises(runner.Diverged, match=r"criteria.divergence_abs = 1.0 m at t = 0.7 s"):
        runner.check_divergence(series, CRITERIA)


@pytest.mark.parametrize("x", [
    [0.5, -2.0, 1.0], [-0.0], [], [np.nan], [1.0, np.nan, -3.0], [np.inf, -1.0],
    [-np.inf, np.nan], [2.0, -np.inf, -4.0],
])
def test_max_abs_of_the_metrics_is_over_the_finite_values(x):
    x = np.asarray(x, dtype=float)
    finite = x[np.isfinite(x)]
    assert _max_abs(x) == (float(np.max(np.abs(finite))) if finite.size else None)
