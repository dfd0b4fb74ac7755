"""The realtime command policy (synchronous drives): which command applies at boundary t_k."""

from __future__ import annotations

import pytest

from bridge.core.sync_policy import SyncCommandPolicy

CMD = {"u1": 1.0, "u2": 2.0}


@pytest.fixture
def policy():
    return SyncCommandPolicy(max_age_cycles=2)


def test_command_of_the_previous_cycle_is_on_time(policy):
    policy.offer(4, CMD)
    assert policy.select(5) == (4, CMD)
    assert policy.counts["on_time"] == 1


@pytest.mark.parametrize("j, applied", [(3, True), (2, True), (1, False)])
def test_late_command_is_applied_up_to_max_age(policy, j, applied):
    policy.offer(j, CMD)  # CMD(j) missed boundary j+1; at boundary 5 its age is 4 - j
    assert (policy.select(5) is not None) is applied
    assert policy.counts["late_applied" if applied else "dropped_stale"] == 1


def test_no_command_means_hold(policy):
    assert policy.select(5) is None
    assert sum(policy.counts.values()) == 0


def test_a_newer_command_supersedes_an_unapplied_one(policy):
    policy.offer(3, CMD)
    policy.offer(4, {"u1": 9.0, "u2": 9.0})
    assert policy.select(5) == (4, {"u1": 9.0, "u2": 9.0})
    assert policy.counts == {"on_time": 1, "late_applied": 0, "dropped_stale": 1,
                             "ignored_safe": 0}


def test_each_command_is_applied_once(policy):
    policy.offer(4, CMD)
    policy.select(5)
    assert policy.select(6) is None


def test_max_age_zero_never_applies_late():
    policy = SyncCommandPolicy(max_age_cycles=0)
    policy.offer(3, CMD)
    assert policy.select(5) is None and policy.counts["dropped_stale"] == 1


def test_commands_while_safe_are_ignored_and_counted(policy):
    policy.offer(4, CMD)
    policy.discard()
    assert policy.select(5) is None and policy.counts["ignored_safe"] == 1



def test_outcomes_accumulate_over_a_run(policy):
    """Sixteen boundaries of a run, each outcome counted by hand (max_age_cycles = 2); every
    outcome happens more than once, drops of both kinds interleaved."""
    applied = []
    for k in (1, 2, 3):                   # CMD(k-1) arrives before boundary k: on time
        policy.offer(k - 1, CMD)
        applied.append(policy.select(k))
    applied.append(policy.select(4))      # CMD(3) is late: hold
    policy.offer(3, CMD)
    applied.append(policy.select(5))      # age 5-1-3 = 1: late, applied
    policy.offer(4, CMD)
    applied.append(policy.select(6))      # age 1: late, applied
    applied.append(policy.select(7))      # hold
    policy.offer(6, CMD)
    applied.append(policy.select(10))     # age 10-1-6 = 3 > 2: dropped (1)
    policy.offer(10, CMD)
    policy.offer(11, CMD)                 # CMD(10) superseded: dropped (2)
    applied.append(policy.select(12))     # CMD(11) on time
    applied.append(policy.select(13))     # hold
    policy.offer(12, CMD)
    applied.append(policy.select(16))     # age 3: dropped (3)
    for j in (16, 17):                    # latched safe: never applied
        policy.offer(j, CMD)
        policy.discard()
    assert [a and a[0] for a in applied] == [0, 1, 2, None, 3, 4, None, None, 11, None, None]
    assert policy.counts == {"on_time": 4, "late_applied": 2, "dropped_stale": 3,
                             "ignored_safe": 2}
