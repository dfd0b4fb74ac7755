"""The cycle contract (bridge/core/cycle.py), stated: schedule and its edge cycles, the counter
and its wrap at 256, unwrap, the sequence rules of the receivers, the echo identity and its
inverse lookup, the watchdogs. Pure code: no bus, no clock, no process."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.can import codec as cc
from bridge.core import cycle as cy

ROOT = Path(__file__).resolve().parents[2]
ks = st.integers(min_value=0, max_value=10**9)


# -- schedule ---------------------------------------------------------------------------------
@pytest.mark.parametrize("rate_hz, duration_s, n", [(1000.0, 2.0, 2000), (100.0, 0.5, 50),
                                                    (3.0, 1.0, 3), (1000.0, 0.0004, 0),
                                                    (1000.0, 0.0006, 1), (250.0, 1.0041, 251)])
def test_a_run_has_round_duration_times_rate_cycles(rate_hz, duration_s, n):
    assert cy.Schedule.of(rate_hz, duration_s).n_cycles == cy.cycle_count(duration_s, rate_hz) == n


@pytest.mark.parametrize("rate_hz", [1.0, 100.0, 1000.0, 3000.0, 20_000.0])
def test_edge_cycles_0_and_n_minus_1_and_the_final_sample(rate_hz):
    s = cy.Schedule.of(rate_hz, 1.0)
    assert s.period_s == cy.period_s(rate_hz) == 1.0 / rate_hz
    assert s.t_s(0) == 0.0
    assert s.last_cycle == s.n_cycles - 1
    assert s.t_s(s.last_cycle) == (s.n_cycles - 1) * (1.0 / rate_hz)
    assert s.t_s(s.n_cycles) == s.n_cycles * (1.0 / rate_hz)  # the final sample, t_N
    assert s.t_s(s.n_cycles) == pytest.approx(1.0, rel=1e-15)


def test_t_k_is_computed_from_k_never_accumulated():
    """1e6 cycles at 1 kHz: the running sum drifts, t_k = k * period does not (and with t0 = 0
    it is the very float simulate and lockstep HIL write)."""
    s = cy.Schedule(1000.0, 10**6)
    acc = 0.0
    for _ in range(10**6):
        acc += s.period_s
    k = 10**6
    assert s.t_s(k) == k * 0.001 == 1000.0
    assert acc != s.t_s(k)
    assert all(s.t_s(k) == k * s.period_s for k in (0, 1, 7, 255, 256, 999_999))


def test_t0_offsets_every_sample():
    s = cy.Schedule(100.0, 10, t0_s=2.5)
    assert [s.t_s(k) for k in (0, 1, 9)] == [2.5, 2.5 + 0.01, 2.5 + 9 * 0.01]


@pytest.mark.parametrize("rate_hz, n", [(0.0, 1), (-1.0, 1), (1.0, -1)])
def test_a_schedule_without_time_is_refused(rate_hz, n):
    with pytest.raises(ValueError, match="rate_hz|n_cycles"):
        cy.Schedule(rate_hz, n)


@pytest.mark.parametrize("boundary_k, j, age", [(10, 9, 0), (10, 8, 1), (10, 7, 2), (10, 10, -1),
                                                (0, -1, 0)])
def test_realtime_command_of_cycle_j_is_due_at_boundary_j_plus_1(boundary_k, j, age):
    assert cy.command_age_cycles(boundary_k, j) == age


def test_in_process_command_acts_at_its_own_boundary():
    assert cy.command_age_cycles(10, 10, delay_cycles=0) == 0


# -- counter ----------------------------------------------------------------------------------
@pytest.mark.parametrize("k, counter", [(0, 0), (1, 1), (255, 255), (256, 0), (257, 1),
                                        (511, 255), (512, 0), (10**6, 10**6 % 256)])
def test_counter_wraps_at_256(k, counter):
    assert cy.COUNTER_MOD == 256
    assert cy.counter_of(k) == counter


@pytest.mark.parametrize("counter, after", [(0, 1), (254, 255), (255, 0)])
def test_next_counter_wraps(counter, after):
    assert cy.next_counter(counter) == after


@pytest.mark.parametrize("counter, last_k, k", [
    (0, -1, 0), (5, -1, 5),              # nothing received yet: the counter itself
    (1, 0, 1), (0, 255, 256), (1, 255, 257),   # across the wrap
    (255, 255, 511),                     # the same counter again: a whole turn later
    (10, 300, 266 + 256),                # 300 -> counter 44; 10 is 222 cycles ahead
])
def test_unwrap_next_is_the_first_cycle_after_the_last_with_this_counter(counter, last_k, k):
    assert cy.unwrap_next(counter, last_k) == k


@pytest.mark.parametrize("counter, newest_k, k", [
    (0, 0, 0), (255, 256, 255), (0, 256, 256), (254, 257, 254), (1, 255, 1), (2, 1, -254)])
def test_unwrap_latest_is_the_last_cycle_not_after_the_newest(counter, newest_k, k):
    assert cy.unwrap_latest(counter, newest_k) == k


@given(k=ks, ahead=st.integers(min_value=1, max_value=cy.COUNTER_MOD))
def test_unwrap_next_recovers_k_up_to_256_cycles_ahead(k, ahead):
    last = k - ahead
    assert cy.unwrap_next(cy.counter_of(k), last) == k


@given(k=ks, behind=st.integers(min_value=0, max_value=cy.COUNTER_MOD - 1))
def test_unwrap_latest_recovers_k_up_to_255_cycles_behind(k, behind):
    assert cy.unwrap_latest(cy.counter_of(k), k + behind) == k


@given(k=ks, off=st.integers(min_value=-cy.HALF_WINDOW + 1, max_value=cy.HALF_WINDOW))
def test_unwrap_nearest_recovers_k_from_a_guess_within_half_a_turn(k, off):
    """A guess off by up to 127 cycles either way -- far behind a missed turn or more -- is enough."""
    assert cy.unwrap_nearest(cy.counter_of(k), k + off) == k


@pytest.mark.parametrize("counter, guess_k, k", [
    (0, 0, 0), (0, 600, 512), (255, 0, -1), (10, 700, 778), (128, 0, -128)])  # the tie: earlier
def test_unwrap_nearest_takes_the_nearest_turn(counter, guess_k, k):
    assert cy.unwrap_nearest(counter, guess_k) == k


@given(k=ks, last=ks)
def test_unwraps_carry_the_counter_and_stay_in_their_window(k, last):
    c = cy.counter_of(k)
    nxt, latest = cy.unwrap_next(c, last), cy.unwrap_latest(c, last)
    assert cy.counter_of(nxt) == cy.counter_of(latest) == c
    assert last < nxt <= last + cy.COUNTER_MOD
    assert last - cy.COUNTER_MOD < latest <= last


# -- sequence rules ---------------------------------------------------------------------------
@pytest.mark.parametrize("counter, last, expected, verdict", [
    (7, None, None, None),               # first frame: accepted as a start
    (8, 7, None, None),                  # the one after the last
    (0, 255, None, None),                # ... across the wrap
    (7, 7, None, cy.REPEATED),
    (6, 7, None, cy.STALE),
    (136, 7, None, cy.STALE),            # 128 behind the expected 8: behind
    (135, 7, None, cy.OUT_OF_SEQUENCE),  # 127 ahead of 8: frames lost
    (9, 7, None, cy.OUT_OF_SEQUENCE),
    (1, 255, None, cy.OUT_OF_SEQUENCE),
    (44, None, 44, None),                # lockstep plant: its own cycle's counter
    (44, 44, 44, cy.REPEATED),           # repeated wins over expected
    (43, None, 44, cy.STALE),
    (45, None, 44, cy.OUT_OF_SEQUENCE),
    (0, 200, 256, None),                 # expected given as k: compared mod 256
])
def test_lockstep_sequence_rule(counter, last, expected, verdict):
    assert cy.sequence_verdict(counter, last, expected) == verdict


@pytest.mark.parametrize("counter, last, newest, verdict", [
    (5, None, 5, None), (3, None, 5, None),        # any published cycle, nothing yet
    (6, None, 5, cy.OUT_OF_SEQUENCE),              # no such cycle yet
    (5, 3, 5, None), (4, 3, 5, None),              # after the last, skips allowed
    (3, 3, 5, cy.REPEATED), (2, 3, 5, cy.STALE),
    (1, 254, 2, None),                             # across the wrap
    (255, 254, 2, None), (254, 254, 2, cy.REPEATED), (253, 254, 2, cy.STALE),
    (3, 254, 2, cy.OUT_OF_SEQUENCE),
])
def test_realtime_window_rule(counter, last, newest, verdict):
    assert cy.window_verdict(counter, last, newest) == verdict


@pytest.mark.parametrize("last_k, resync, counter, expected", [
    (-1, None, 0, 0),          # first PDU: cycle 0
    (9, 9, 10, 10),            # in sequence
    (255, 255, 0, 0),          # across the wrap
    (9, 12, 13, 13),           # re-synchronised on 12 (10, 11 lost): 13 is accepted
    (9, 12, 10, 10),           # ... a late 10 is still the one after the last received
    (9, 12, 14, 10),           # a stray frame ahead does not derail it
    (255, 2, 3, 3),            # resync across the wrap
])
def test_lockstep_expected_counter_after_loss(last_k, resync, counter, expected):
    assert cy.lockstep_expected(last_k, resync, counter) == expected


@given(k=ks, lost=st.integers(min_value=1, max_value=cy.HALF_WINDOW - 1))
def test_after_lost_frames_the_next_pdu_is_out_of_sequence_then_the_sequence_resumes(k, lost):
    """Receiver side of lockstep: PDUs k+1 .. k+lost never arrive; the one after them is out of
    sequence (the receiver re-synchronises on it), and the next one is accepted again."""
    last_counter = cy.counter_of(k)
    first = cy.counter_of(k + 1 + lost)
    verdict = cy.sequence_verdict(first, last_counter, cy.lockstep_expected(k, last_counter, first))
    assert verdict == cy.OUT_OF_SEQUENCE
    after = cy.counter_of(k + 2 + lost)
    assert cy.sequence_verdict(after, first, cy.lockstep_expected(k, first, after)) is None


# -- echo identity ----------------------------------------------------------------------------
@pytest.mark.parametrize("acted_k, safe, code, counter", [
    (-1, None, cy.Echo.INITIAL, 0),          # before any command: u(0)
    (0, None, cy.Echo.COMMAND, 0),
    (300, None, cy.Echo.COMMAND, 44),        # the counter of the cycle it answered
    (255, None, cy.Echo.COMMAND, 255),
    (256, None, cy.Echo.COMMAND, 0),
    (300, "hold", cy.Echo.SAFE_HOLD, 44),    # the watchdog holds the last valid one
    (-1, "hold", cy.Echo.INITIAL, 0),        # held before any command: still u(0)
    (-1, "zero", cy.Echo.SAFE_ZERO, 0),      # zero wins
    (300, "zero", cy.Echo.SAFE_ZERO, 44),
])
def test_echo_identity_of_each_code(acted_k, safe, code, counter):
    assert cy.echo_identity(acted_k, safe) == cy.EchoIdentity(code, counter)


def test_echo_codes_are_the_dbc_choices():
    codec = cc.Codec(cc.DEFAULT_DBC)
    assert {codec.echo_name(codec.echo_code(e)) for e in cy.Echo} == {e.value for e in cy.Echo}


def _ring() -> cy.CommandRing:
    return cy.CommandRing(("u1", "u2"), {"u1": 1.0, "u2": 2.0})


@pytest.mark.parametrize("sent_k", [0, 1, 255, 256, 300, 10**6])
def test_the_echo_of_a_command_names_what_was_sent(sent_k):
    ring = _ring()
    cmd = {"u1": 0.5, "u2": float(sent_k)}
    ring.record(sent_k, cmd)
    echo = cy.echo_identity(sent_k, None)
    assert ring.acted(echo.code, echo.counter) == cmd


def test_the_echo_resolves_initial_and_zero_without_the_ring():
    ring = _ring()
    ring.record(0, {"u1": 9.0, "u2": 9.0})
    assert ring.acted(cy.Echo.INITIAL, 0) == {"u1": 1.0, "u2": 2.0}
    assert ring.acted(cy.Echo.SAFE_ZERO, 0) == {"u1": 0.0, "u2": 0.0}


def test_a_slot_never_written_is_the_unseen_value():
    assert _ring().acted(cy.Echo.COMMAND, 17) == {"u1": 0.0, "u2": 0.0}
    ring = cy.CommandRing(("u1",), {"u1": 1.0}, unseen={"u1": 1.0})
    assert ring.acted(cy.Echo.COMMAND, 17) == {"u1": 1.0}


def test_the_ring_holds_256_commands():
    ring = _ring()
    for j in range(512):
        ring.record(j, {"u1": float(j), "u2": 0.0})
    assert [ring.acted(cy.Echo.COMMAND, c)["u1"] for c in (0, 255)] == [256.0, 511.0]


def test_a_held_command_is_resolved_once_while_the_ring_wraps():
    """The plant holds CMD(300) for good; the controller keeps sending and the ring wraps."""
    ring = _ring()
    ring.record(300, {"u1": 3.0, "u2": 3.0})
    echo = cy.echo_identity(300, "hold")
    assert ring.acted(echo.code, echo.counter) == {"u1": 3.0, "u2": 3.0}
    for j in range(301, 301 + 300):
        ring.record(j, {"u1": -1.0, "u2": -1.0})
    assert ring.acted(echo.code, echo.counter) == {"u1": 3.0, "u2": 3.0}


def test_slot_is_the_dict_a_decoder_writes_into():
    ring = _ring()
    ring.slot(258).update(u1=4.0, u2=5.0)
    assert ring.acted(cy.Echo.COMMAND, 2) == {"u1": 4.0, "u2": 5.0}


# -- watchdogs --------------------------------------------------------------------------------
@pytest.mark.parametrize("limit", [1, 2, 3, 50])
def test_watchdog_trips_on_the_cycle_the_count_reaches_its_limit(limit):
    w = cy.Watchdog(limit)
    trips = [w.miss() for _ in range(limit + 3)]
    assert trips == [False] * (limit - 1) + [True] + [False] * 3
    assert w.tripped and w.missed == limit + 3


@pytest.mark.parametrize("limit", [1, 2, 5])
def test_a_valid_frame_one_cycle_before_the_limit_restarts_the_count(limit):
    w = cy.Watchdog(limit)
    assert not any(w.miss() for _ in range(limit - 1))
    w.valid()
    assert not w.tripped and w.missed == 0
    assert [w.miss() for _ in range(limit)][-1] is True


def test_an_unarmed_watchdog_does_not_count_until_the_first_valid_frame():
    """The realtime plant: start-up of the controller is not a fault."""
    w = cy.Watchdog(2, armed=False)
    assert not any(w.miss() for _ in range(1000)) and w.missed == 0
    w.arm()  # a valid command arrived, even one too old to apply
    assert [w.miss(), w.miss()] == [False, True]


def test_a_trip_is_reported_again_after_recovery():
    w = cy.Watchdog(2)
    assert [w.miss(), w.miss(), w.miss()] == [False, True, False]
    w.valid()
    assert [w.miss(), w.miss()] == [False, True]


def test_a_watchdog_without_cycles_is_refused():
    with pytest.raises(ValueError, match="limit_cycles"):
        cy.Watchdog(0)


# -- one place --------------------------------------------------------------------------------
def test_the_contract_is_pure():
    """No I/O, no clock, no import from another room of the bridge."""
    tree = ast.parse((ROOT / "bridge/core/cycle.py").read_text())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported <= {"__future__", "enum", "dataclasses", "typing", "collections.abc"}


def test_no_module_re_derives_the_counter_unwrap():
    """Every ``% COUNTER_MOD`` / ``% 256`` of the runtime code is in the contract."""
    offenders = []
    for root in ("bridge", "controller", "smc_hil"):
        for path in sorted((ROOT / root).rglob("*.py")):
            if path == ROOT / "bridge/core/cycle.py":
                continue
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if "% COUNTER_MOD" in line or "% 256" in line:
                    offenders.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert offenders == []
