"""DurationLog: per-cycle timing samples in constant memory, percentiles within 0.8 %."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.core.lifecycle import DurationLog, percentiles_us

#: Half a bin (1/64 octave) relative: the middle of the bin is at most this far from a sample.
TOLERANCE = 2 ** (1 / 64) - 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 10**11), min_size=1, max_size=400))
def test_percentiles_are_within_half_a_bin_of_the_exact_ones(samples):
    log = DurationLog()
    for ns in samples:
        log.append(ns)
    got = percentiles_us(log)
    ordered = sorted(samples)
    assert got["max_us"] == max(samples) / 1e3  # exact
    for key, q in (("p50_us", 0.5), ("p99_us", 0.99)):
        # the bin of the sample at rank floor(q (n - 1)) (numpy's "lower" percentile)
        exact = ordered[int(q * (len(ordered) - 1))] / 1e3
        assert got[key] == pytest.approx(exact, rel=TOLERANCE, abs=1e-9)


def test_lognormal_round_trips_match_numpy():
    x = np.random.default_rng(1).lognormal(13, 0.5, 50_000).astype(int)
    log = DurationLog()
    for ns in x.tolist():
        log.append(ns)
    got, exact = percentiles_us(log), percentiles_us(x)
    for key in exact:
        assert got[key] == pytest.approx(exact[key], rel=TOLERANCE)


def test_memory_does_not_grow_with_the_samples():
    log = DurationLog()
    bins = len(log.counts)
    for ns in range(0, 10**9, 997):
        log.append(ns)
    assert len(log.counts) == bins and len(log) == len(range(0, 10**9, 997))


def test_empty_and_zero():
    assert percentiles_us(DurationLog()) == {"p50_us": None, "p99_us": None, "max_us": None}
    log = DurationLog()
    log.append(0)
    assert percentiles_us(log) == {"p50_us": 0.0, "p99_us": 0.0, "max_us": 0.0}
