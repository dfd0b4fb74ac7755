"""Why a CiA 402 SYNC missed its deadline (issue 21 item 5: a run's exit 5 names its cause):
the TPDO wait of the last cycle, the master's own work, or a late wake-up."""

import pytest

from bridge.protocols.cia402.link import MISS_CAUSES, miss_cause, miss_record

DEADLINE_NS, LATE_AFTER_NS = 10_000_000, 500_000


@pytest.mark.parametrize("now_ns, tpdos_done_ns, cause", [
    (DEADLINE_NS - 300_000, DEADLINE_NS - 800_000, "wake-up"),          # waiting in time
    (DEADLINE_NS + LATE_AFTER_NS, DEADLINE_NS - 800_000, "wake-up"),    # at the limit: in time
    (DEADLINE_NS + LATE_AFTER_NS + 1, DEADLINE_NS - 800_000, "cycle"),  # TPDOs in, work ran on
    (DEADLINE_NS + 2_000_000, DEADLINE_NS + LATE_AFTER_NS, "cycle"),    # TPDOs in at the limit
    (DEADLINE_NS + 2_000_000, DEADLINE_NS + LATE_AFTER_NS + 1, "tpdos"),  # still waiting for them
])
def test_a_miss_is_put_down_to_what_held_the_master_past_the_deadline(now_ns, tpdos_done_ns, cause):
    assert miss_cause(now_ns, DEADLINE_NS, LATE_AFTER_NS, tpdos_done_ns) == cause
    assert cause in MISS_CAUSES


def test_a_miss_record_says_where_the_time_went_in_microseconds():
    sent = 1_000_000_000
    record = miss_record(41, "tpdos", sent, sent + 2_345_600, sent + 2_500_000, 1_700_049)
    assert record == {"k": 41, "cause": "tpdos", "answer_us": 2345.6, "work_us": 154.4,
                      "late_us": 1700.0}
