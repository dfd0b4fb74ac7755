"""The realtime command policy (synchronous drives): which command applies at boundary t_k."""

from __future__ import annotations

import pytest

from bridge.sync_policy import SyncCommandPolicy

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
