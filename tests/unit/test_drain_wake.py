"""The trace relay's wake period on a timer (bridge/can/drain.py, issue 16 item 6): at the rate
the last tick measured, the next tick finds half of the socket's queue filled -- a 1 kHz CiA 402
bus puts 8-9 datagrams into each 1 ms tick of a queue of 10, so a tick 0.2 ms late lost frames
-- never longer than the configured period, never shorter than MIN_WAKE_S."""

from __future__ import annotations

import pytest

from bridge.can.drain import MIN_WAKE_S, QUEUE_SHARE, next_wake_s, queue_datagrams

PERIOD_S, QUEUE = 0.001, 10


@pytest.mark.parametrize(("elapsed_s", "taken", "expected_s"), [
    (0.0011, 0, PERIOD_S),              # an idle bus
    (0.0011, 3, PERIOD_S),              # smc-dbc: 3 frames a cycle
    (0.001, 5, PERIOD_S),               # exactly the share: the period stays
    (0.0011, 9, 0.0011 * 5 / 9),        # CiA 402: SYNC + 2 RPDO + 5 TPDO and heartbeats
    (0.003, 10, PERIOD_S),              # a stalled tick: the queue was full, the rate no higher
    (0.0002, 10, MIN_WAKE_S),           # denser than the floor allows
], ids=["idle", "smc-dbc", "at-the-share", "cia402", "stalled-tick", "floor"])
def test_the_next_tick_finds_the_share_of_the_queue_at_the_measured_rate(elapsed_s, taken, expected_s):
    assert next_wake_s(PERIOD_S, elapsed_s, taken, QUEUE) == pytest.approx(expected_s, rel=1e-12)


def test_steady_traffic_settles_at_the_share_and_a_stall_does_not_shorten_it_for_good():
    rate_per_s, overhead_s = 8500.0, 5e-5   # a 1 kHz CiA 402 bus and its heartbeats
    period_s, periods = PERIOD_S, []
    for tick in range(12):
        elapsed_s = period_s + overhead_s + (0.004 if tick == 6 else 0.0)  # tick 6 is late
        taken = min(QUEUE, round(rate_per_s * elapsed_s))
        period_s = next_wake_s(PERIOD_S, elapsed_s, taken, QUEUE)
        periods.append(period_s)
    assert all(rate_per_s * (p + overhead_s) <= QUEUE * QUEUE_SHARE + 1 for p in periods[1:6])
    assert periods[-1] == pytest.approx(periods[5], rel=0.2)


def test_the_queue_length_is_the_kernels():
    assert queue_datagrams() >= 1
