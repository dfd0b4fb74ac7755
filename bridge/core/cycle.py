"""The cycle contract, written once: what acts when, which cycle a frame belongs to, which
command a plant's echo names, when a receiver rejects a frame, when a watchdog trips.

Every loop calls these -- ``simulate``, the plant's lockstep and realtime loops, the controller's
link, the in-process fault channel, the bus-fault layer, the simulated CiA 402 cell, the log
merge and the monitor -- so a change of the rule is one change here. Pure: no I/O, no clock, no
import from another room of the bridge.

Schedule
    A run of ``duration_s`` at ``rate_hz`` has N = round(duration_s * rate_hz) cycles k = 0 ..
    N-1 and one last sample k = N. Cycle k samples y(t_k) at t_k = t0 + k * period, period =
    1 / rate_hz, computed from k (never accumulated: no float drift); the controller answers
    with u_k. ``simulate`` and lockstep HIL apply u_k over [t_k, t_k+1). Realtime HIL works as
    synchronous drives: u_k acts from the next boundary on, over [t_k+1, t_k+2)
    (:data:`TRANSPORT_DELAY_CYCLES`), so the command applied at boundary k is
    :func:`command_age_cycles` old.

Actuation phase
    ``phase`` (``timing.actuation_phase``, ``simulate --actuation-phase``), a fraction of the
    period, 0 <= phase <= 1, puts the instant where u_k starts to act at a_k = t_k + phase *
    period (:func:`actuation_time_s`). The plant steps [t_k, a_k) with the command in force
    (u_k-1 when every command came in time) and [a_k, t_k+1) with u_k (:func:`sub_steps`).
    phase 0 is ``simulate``'s sequential loop and lockstep as they were (one step, u_k over
    [t_k, t_k+1)); phase 1 is realtime as it was and ``simulate --coupling parallel`` (one
    step with u_k-1; a_k = t_k+1: :func:`actuation_delay_cycles` = 1). Realtime with
    0 < phase < 1: the command of cycle k must arrive before the wall-clock instant a_k; one that
    arrives later is late (counted) and acts from the next instant a_k+1 if it is still the
    newest then (a command of k+1 that made a_k+1 supersedes it) and young enough
    (``timing.command_max_age_cycles``), as :mod:`bridge.core.sync_policy` decides.

Counter
    Every cyclic PDU carries k mod 256 (:data:`COUNTER_MOD`, the E2E profile 5 alive counter),
    never k. A receiver turns it back into k from the cycle it last knew: :func:`unwrap_next`
    (the first k after the last one: a sender that only moves forward, possibly skipping) or
    :func:`unwrap_latest` (the last k not after the newest that exists: a reply to a cycle
    already published).

Echo identity
    The measurement PDU of y(t_k) names the command that acted over [t_k-1, t_k) -- the one the
    plant was stepped with, not the one chosen at t_k -- by identity, never by value
    (:func:`echo_identity`): COMMAND with its cycle mod 256, INITIAL (u(0), before any command),
    SAFE_ZERO (u = 0, latched), SAFE_HOLD (the last valid command, latched, with its counter).
    The sender of the commands resolves it with a :class:`CommandRing` (the last 256 commands).

Sequence rules
    Lockstep receivers expect one counter (:func:`sequence_verdict`): the cycle's own (the
    plant: k; the controller: the one after the last received, :func:`lockstep_expected`).
    Realtime receivers accept any counter after the last accepted and not after the newest
    cycle that exists (:func:`window_verdict`). A rejected frame is ``repeated`` (the last
    accepted counter again), ``stale`` (behind it) or ``out_of_sequence`` (ahead: frames were
    lost; lockstep re-synchronises on it); half the counter range decides behind from ahead.

Watchdogs
    A :class:`Watchdog` counts consecutive cycles without a valid frame and trips on the cycle
    the count reaches its limit: the plant's command watchdog (``watchdog.command_cycles``;
    realtime: armed by the first valid command received, as a drive holds still until its
    master first commands it), the controller's measurement watchdog
    (``watchdog.measurement_cycles``, armed from the start). A valid frame resets it.

>>> s = Schedule.of(rate_hz=1000.0, duration_s=0.5)
>>> s.n_cycles, s.t_s(0), s.t_s(s.last_cycle), counter_of(s.last_cycle)
(500, 0.0, 0.499, 243)
>>> unwrap_next(counter_of(300), last_k=299), unwrap_latest(counter_of(298), newest_k=300)
(300, 298)
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

#: Counter modulus of the cyclic PDUs (the one-byte alive counter of E2E profile 5).
COUNTER_MOD = 256
#: Counter distances at or beyond this are "behind" (stale), below it "ahead" (frames lost).
HALF_WINDOW = COUNTER_MOD // 2
#: Realtime: the command answering cycle k acts from boundary k + this on [cycles].
TRANSPORT_DELAY_CYCLES = 1
#: Actuation phases of the loops as they were: u_k acts at t_k (sequential, lockstep) or a
#: whole period later, at t_k+1 (realtime, ``--coupling parallel``) [fraction of the period].
PHASE_AT_SAMPLE, PHASE_NEXT_BOUNDARY = 0.0, 1.0

REPEATED, STALE, OUT_OF_SEQUENCE = "repeated", "stale", "out_of_sequence"
#: Every reason the sequence rules reject a frame for.
SEQUENCE_REASONS = (REPEATED, STALE, OUT_OF_SEQUENCE)


# -- schedule ---------------------------------------------------------------------------------
def period_s(rate_hz: float) -> float:
    """The cycle period [s] of ``rate_hz`` [Hz]."""
    return 1.0 / rate_hz


def cycle_count(duration_s: float, rate_hz: float) -> int:
    """N, the cycles of a run of ``duration_s`` [s] at ``rate_hz`` [Hz] (k = 0 .. N-1)."""
    return round(duration_s * rate_hz)


def cycle_time_s(k: int, period: float, t0_s: float = 0.0) -> float:
    """t_k = t0 + k * period [s], from k: never a running sum (no drift over long runs)."""
    return t0_s + k * period


@dataclass(frozen=True)
class Schedule:
    """The cycles of one run: ``n_cycles`` periods of 1 / ``rate_hz`` from ``t0_s`` [s]."""

    rate_hz: float
    n_cycles: int
    t0_s: float = 0.0
    period_s: float = field(init=False)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if self.n_cycles < 0:
            raise ValueError(f"n_cycles must be >= 0, got {self.n_cycles!r}")
        object.__setattr__(self, "period_s", period_s(self.rate_hz))

    @classmethod
    def of(cls, rate_hz: float, duration_s: float, t0_s: float = 0.0) -> Schedule:
        """The schedule of a run of ``duration_s`` [s] at ``rate_hz`` [Hz]."""
        return cls(rate_hz, cycle_count(duration_s, rate_hz), t0_s)

    @property
    def last_cycle(self) -> int:
        """N-1, the last cycle that is stepped (k = N is the final sample only)."""
        return self.n_cycles - 1

    def t_s(self, k: int) -> float:
        """t_k [s] (k = N: the end of the run, time of the final sample)."""
        return cycle_time_s(k, self.period_s, self.t0_s)


def command_age_cycles(boundary_k: int, j: int,
                       delay_cycles: int = TRANSPORT_DELAY_CYCLES) -> int:
    """Age at boundary t_k of the command answering cycle j [cycles]: 0 = on time (it acts
    from boundary j + ``delay_cycles`` on), > 0 late."""
    return boundary_k - delay_cycles - j


# -- actuation phase ----------------------------------------------------------------------------
class SubStep(NamedTuple):
    """One plant step of a cycle: from ``t_s`` [s] for ``h_s`` [s], with the cycle's new
    command (``new``: u_k) or the one in force before it (u_k-1)."""

    t_s: float
    h_s: float
    new: bool


def check_phase(phase: float) -> float:
    """``phase`` as a float if 0 <= phase <= 1, else ValueError (the caller names the key)."""
    phase = float(phase)
    if not 0.0 <= phase <= 1.0:
        raise ValueError(f"actuation phase must be within [0, 1], got {phase!r}")
    return phase


def actuation_delay_cycles(phase: float) -> int:
    """Whole periods between y(t_k) and the boundary that opens the interval of the cycle
    where u_k first acts: 1 at phase 1 (a_k = t_k+1), else 0 (a_k within [t_k, t_k+1))."""
    return TRANSPORT_DELAY_CYCLES if phase >= PHASE_NEXT_BOUNDARY else 0


def actuation_time_s(k: int, period: float, phase: float, t0_s: float = 0.0) -> float:
    """a_k = t_k + phase * period [s], the instant from which the command of cycle k acts
    (phase 1: t_k+1 itself, from k + 1, as every t_k)."""
    if phase >= PHASE_NEXT_BOUNDARY:
        return cycle_time_s(k + 1, period, t0_s)
    return cycle_time_s(k, period, t0_s) + phase * period


def sub_steps(k: int, period: float, phase: float, t0_s: float = 0.0) -> tuple[SubStep, ...]:
    """The plant steps of cycle k over [t_k, t_k+1): phase 0 one step with u_k, phase 1 one
    step with the command in force, else [t_k, a_k) with that and [a_k, t_k+1) with u_k.

    The first step is ``phase * period`` long from t_k, so it ends on a_k as the FMU adds
    them; the second ends on t_k+1 up to rounding (the FMU's time tolerance takes it).
    """
    t = cycle_time_s(k, period, t0_s)
    if phase <= PHASE_AT_SAMPLE:
        return (SubStep(t, period, True),)
    if phase >= PHASE_NEXT_BOUNDARY:
        return (SubStep(t, period, False),)
    h = phase * period
    a = t + h
    return SubStep(t, h, False), SubStep(a, cycle_time_s(k + 1, period, t0_s) - a, True)


# -- counter ----------------------------------------------------------------------------------
def counter_of(k: int) -> int:
    """The counter a PDU of cycle k carries (k mod 256)."""
    return k % COUNTER_MOD


def next_counter(counter: int) -> int:
    """The counter after ``counter`` (255 -> 0)."""
    return (counter + 1) % COUNTER_MOD


def unwrap_next(counter: int, last_k: int) -> int:
    """The first cycle after ``last_k`` that carries ``counter`` (last_k = -1: none yet, so
    the counter itself). Within 256 cycles after ``last_k`` this is the cycle that was sent."""
    return last_k + 1 + (counter - last_k - 1) % COUNTER_MOD


def unwrap_latest(counter: int, newest_k: int) -> int:
    """The last cycle not after ``newest_k`` that carries ``counter``: a reply to a cycle
    already published, at most 255 cycles old."""
    return newest_k - (newest_k - counter) % COUNTER_MOD



def unwrap_nearest(counter: int, guess_k: int) -> int:
    """The cycle carrying ``counter`` nearest to ``guess_k`` (ties: the earlier one), for a
    receiver that knows the cycle roughly from elsewhere -- realtime bus time -- and may have
    missed 256 cycles or more (the counter alone would take a whole turn for none)."""
    return guess_k + (counter - guess_k + HALF_WINDOW) % COUNTER_MOD - HALF_WINDOW


# -- sequence rules of the receivers ------------------------------------------------------------
def sequence_verdict(counter: int, last: int | None, expected: int | None) -> str | None:
    """Lockstep: None if a frame with ``counter`` may be acted on, else why not.

    ``last``: the last accepted counter of the frame (None: none yet); ``expected``: the
    counter the receiver knows must come (None: ``last`` + 1; with neither, any is accepted).
    Ahead of the expected one is ``out_of_sequence`` (the caller re-synchronises on it).
    """
    if counter == last:
        return REPEATED
    if expected is None:
        if last is None:
            return None
        expected = last + 1
    delta = (counter - expected) % COUNTER_MOD
    if delta == 0:
        return None
    return STALE if delta >= HALF_WINDOW else OUT_OF_SEQUENCE


def window_verdict(counter: int, last: int | None, newest: int) -> str | None:
    """Realtime: None if ``counter`` is after ``last`` (the last accepted; None: none yet) and
    not after ``newest`` (the newest cycle's counter: no later one exists), else why not."""
    if (newest - counter) % COUNTER_MOD >= HALF_WINDOW:
        return OUT_OF_SEQUENCE
    if last is None:
        return None
    behind = (last - counter) % COUNTER_MOD
    if behind == 0:
        return REPEATED
    return STALE if behind < HALF_WINDOW else None


def lockstep_expected(last_k: int, resync: int | None, counter: int) -> int:
    """The counter a lockstep measurement must carry: the one after ``last_k`` (the last cycle
    received) -- or, after lost frames, when the receiver re-synchronised on a PDU ahead
    (``resync``, its last accepted counter, rejected as out of sequence), the one after that
    PDU if ``counter`` claims it. A fixed k + 1 would reject every PDU after a lost one; a
    stray frame ahead does not derail the sequence either."""
    if resync is not None and resync != counter_of(last_k) and counter == next_counter(resync):
        return counter
    return counter_of(last_k + 1)


# -- echo identity ------------------------------------------------------------------------------
class Echo(enum.StrEnum):
    """What acted over [t_k-1, t_k) (the DBC's ``echo_code`` choices, by name)."""

    COMMAND = "COMMAND"
    INITIAL = "INITIAL"
    SAFE_ZERO = "SAFE_ZERO"
    SAFE_HOLD = "SAFE_HOLD"


# Bound once: an enum member's attribute lookup costs about 0.2 us on Python 3.11, per cycle.
_COMMAND, _INITIAL = Echo.COMMAND, Echo.INITIAL
_SAFE_ZERO, _SAFE_HOLD = Echo.SAFE_ZERO, Echo.SAFE_HOLD


class EchoIdentity(NamedTuple):
    """The identity the measurement PDU carries: ``code`` and ``counter`` (0 unless COMMAND or
    SAFE_HOLD). A named tuple: immutable, and cheap enough to build every cycle."""

    code: Echo
    counter: int


def echo_identity(acted_k: int, safe_action: str | None) -> EchoIdentity:
    """The identity of the command that acted over the step just taken.

    ``acted_k``: the cycle whose command acted (-1: the initial command); ``safe_action``:
    None while running, ``"zero"`` / ``"hold"`` once the plant latched its safe action.
    """
    code = (_SAFE_ZERO if safe_action == "zero" else _INITIAL if acted_k < 0
            else _SAFE_HOLD if safe_action == "hold" else _COMMAND)
    return EchoIdentity(code, max(acted_k, 0) % COUNTER_MOD)


class CommandRing:
    """The commands a controller side sent, to resolve the plant's echo (the inverse lookup).

    The command of cycle j sits in slot j mod 256, the values an echo counter can name; a slot
    never written holds ``unseen`` (default: zero). SAFE_HOLD is resolved once and kept: the
    ring wraps while the plant holds. Values are as the plant decoded them (the caller
    quantizes, or decodes into :meth:`slot`).
    """

    def __init__(self, names: Sequence[str], initial: Mapping[str, float],
                 unseen: Mapping[str, float] | None = None) -> None:
        self.zero = dict.fromkeys(names, 0.0)
        self.initial = dict(initial)
        fill = self.zero if unseen is None else unseen
        self.slots = [dict(fill) for _ in range(COUNTER_MOD)]
        self.held: dict[str, float] | None = None

    def slot(self, j: int) -> dict[str, float]:
        """The slot of cycle j (decoded into in place by the caller)."""
        return self.slots[counter_of(j)]

    def record(self, j: int, cmd: dict[str, float]) -> None:
        """The command answering cycle j was sent (the ring keeps ``cmd`` itself)."""
        self.slots[counter_of(j)] = cmd

    def acted(self, code: str, counter: int) -> Mapping[str, float]:
        """The values of the command the echo (``code``, ``counter``) names."""
        if code == _SAFE_HOLD:
            if self.held is None:
                self.held = dict(self.slots[int(counter)])
            return self.held
        if code == _INITIAL:
            return self.initial
        if code == _SAFE_ZERO:
            return self.zero
        return self.slots[int(counter)]


# -- watchdogs --------------------------------------------------------------------------------
class Watchdog:
    """Consecutive cycles without a valid frame; trips on the cycle the count reaches
    ``limit_cycles``. ``armed=False``: it counts only from the first valid frame (or
    :meth:`arm`) on."""

    __slots__ = ("limit_cycles", "armed", "missed")

    def __init__(self, limit_cycles: int, armed: bool = True) -> None:
        if limit_cycles < 1:
            raise ValueError(f"limit_cycles must be >= 1, got {limit_cycles!r}")
        self.limit_cycles, self.armed, self.missed = limit_cycles, armed, 0

    def valid(self) -> None:
        """A cycle with a valid frame: the count restarts; the watchdog is armed."""
        self.missed, self.armed = 0, True

    def arm(self) -> None:
        """Count from now on (a valid frame arrived, even one not used)."""
        self.armed = True

    def miss(self) -> bool:
        """A cycle without a valid frame; True on the cycle the watchdog trips."""
        if not self.armed:
            return False
        self.missed += 1
        return self.missed == self.limit_cycles

    @property
    def tripped(self) -> bool:
        """At or past its limit since the last valid frame."""
        return self.missed >= self.limit_cycles
