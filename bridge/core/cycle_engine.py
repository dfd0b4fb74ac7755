"""The one cycle engine of every realtime path: plant process, controller process, the CiA 402
master and the simulated drives (what ros2_control, SOEM and lely-core do, for one Python loop).

- **Absolute deadlines** ``start + k period`` on the monotonic clock (``time.perf_counter_ns``):
  sleep until ``spin_s`` (at most :data:`MAX_SPIN_FRACTION` of the period) before the deadline
  (Python >= 3.11 sleeps with ``clock_nanosleep(TIMER_ABSTIME)``), then spin, polling the bus
  if asked.
- **Set-up** (:meth:`CycleEngine.setup`, from ``[timing]``): SCHED_FIFO at
  ``realtime_priority``, ``mlockall`` (``lock_memory``), CPU affinity (``cpu_affinity``), timer
  slack 1 ns. Each falls back where it is not permitted, with an event in the process's log.
- **No collector in the cycle**: :meth:`start` freezes every object made during set-up
  (``gc.freeze``) and disables the collector; :meth:`slack` runs a young-generation collection
  and drains the row ring at a known slack point, after the cycle's send, never inside
  receive-compute-send.
- **Accounting**: every cycle is exactly one of ``on_time`` (woke within ``late_after_s`` of its
  deadline), ``late`` (later, but inside its period: it still ran) or ``skipped`` (a whole period
  missed: it never ran). Whole missed periods are skipped, never caught up in a burst.
  ``deadline_misses = late + skipped``. Lateness samples go to a preallocated array.

:class:`RowRing` is the log of a realtime loop: rows are stored into a preallocated array inside
the cycle and written to CSV in the slack (at most ``drain_rows`` per slack), so a crash loses at
most the rows of the last few cycles and the cycle itself does no file I/O.
"""

from __future__ import annotations

import csv
import ctypes
import gc
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bridge.core.lifecycle import percentiles_us

#: prctl option to set this thread's timer slack [ns] (Linux); 1 ns makes sleeps wake on time.
PR_SET_TIMERSLACK = 29
#: mlockall flags (Linux <sys/mman.h>): current and future pages.
MCL_CURRENT, MCL_FUTURE = 1, 2
#: Rows written per slack point at most (a burst of late rows must not eat a cycle).
DRAIN_ROWS = 64
#: Rows kept before a slack point writes them (one write and flush per this many cycles; a
#: crash loses at most these) and cycles between two young-generation collections.
DRAIN_BATCH, GC_EVERY = 16, 64
#: A column a row does not have (written empty).
NAN = float("nan")
#: The spin before a deadline is at most this fraction of the period: ``spin_s`` is set for
#: 1 kHz (0.2 ms there); at 5 kHz the same spin would be the whole 0.2 ms period, a loop that
#: never sleeps and holds a core the other loops need (2 cores here).
MAX_SPIN_FRACTION = 0.25


@dataclass(frozen=True)
class RealtimeSettings:
    """What a realtime process asks of the OS (``[timing]`` keys; absent = not asked)."""

    priority: int = 0  # SCHED_FIFO priority 1-99; 0: the normal scheduler
    cpu_affinity: tuple[int, ...] = ()  # CPUs the process may run on; (): any
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE): no page faults in the cycle


def apply_settings(settings: RealtimeSettings, event: Callable[..., None]) -> dict[str, bool]:
    """Ask for each setting; ``event(kind, **data)`` logs what was applied and what fell back.
    Returns {setting: applied}."""
    done = {"timer_slack": _timer_slack_1ns()}
    if settings.priority > 0:
        done["sched_fifo"] = set_realtime_priority(settings.priority)
    if settings.lock_memory:
        done["mlockall"] = _mlockall()
    if settings.cpu_affinity:
        done["cpu_affinity"] = _affinity(settings.cpu_affinity)
    for name, ok in done.items():
        value = {"sched_fifo": settings.priority, "cpu_affinity": list(settings.cpu_affinity)}
        event("realtime_setting" if ok else "realtime_fallback", setting=name,
              **({"value": value[name]} if name in value else {}))
    return done


def _timer_slack_1ns() -> bool:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_realtime_priority(priority: int, pid: int = 0) -> bool:
    """SCHED_FIFO at ``priority`` (1-99) for process ``pid`` (0 = this one; threads it starts
    later inherit it); 0 = leave the normal scheduler. False where not permitted.

    On a shared machine a CFS process waits milliseconds for a core; a FIFO one preempts it.
    The loops sleep most of each period and the kernel's RT throttling (95 %) bounds the rest.
    """
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        return False
    return True


def _mlockall() -> bool:
    try:
        return ctypes.CDLL(None, use_errno=True).mlockall(MCL_CURRENT | MCL_FUTURE) == 0
    except (OSError, AttributeError):
        return False


def _affinity(cpus: Sequence[int]) -> bool:
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, AttributeError, ValueError):
        return False
    return True


class CycleEngine:
    """Absolute-deadline pacing with per-cycle accounting (see the module text).

    Parameters
    ----------
    period_s : cycle period [s]
    spin_s : busy-wait this long before each deadline [s] (at most :data:`MAX_SPIN_FRACTION`
        of the period)
    late_after_s : a cycle that wakes later than this after its deadline is ``late`` [s]
    capacity : cycles the lateness array holds (the run's cycle count; more are not recorded)
    """

    def __init__(self, period_s: float, spin_s: float, late_after_s: float, capacity: int) -> None:
        self.period_ns = round(period_s * 1e9)
        self.spin_ns = min(round(spin_s * 1e9), round(MAX_SPIN_FRACTION * self.period_ns))
        self.late_after_ns = round(late_after_s * 1e9)
        self.start_ns = 0
        self.lateness = np.zeros(max(capacity, 1), dtype=np.int64)  # [ns], cycles that ran
        self.n_woken = 0
        self.n_slack = 0
        self.on_time = self.late = self.skipped = 0
        self._gc_was_enabled = gc.isenabled()

    @classmethod
    def paced(cls, period: float, spin_s: float, late_after_s: float | None,
              capacity: int) -> CycleEngine:
        """An engine of ``period`` [s]; ``late_after_s`` None: a cycle is late after half a period."""
        return cls(period, spin_s, period / 2 if late_after_s is None else late_after_s, capacity)

    # -- life cycle ----------------------------------------------------------------------------
    def start(self, start_ns: int | None = None) -> None:
        """Deadline 0 at ``start_ns`` (default now); set-up garbage frozen, collector off."""
        gc.collect()
        gc.freeze()
        gc.disable()
        self.start_ns = time.perf_counter_ns() if start_ns is None else start_ns

    def stop(self) -> None:
        """The collector back as it was (after the loop)."""
        gc.unfreeze()
        if self._gc_was_enabled:
            gc.enable()

    # -- pacing ----------------------------------------------------------------------------
    def deadline_ns(self, k: int, phase: float = 0.0) -> int:
        """Deadline k, or the instant ``phase`` of a period after it (an actuation phase)."""
        return self.start_ns + k * self.period_ns + round(phase * self.period_ns)

    def remaining_s(self, k: int, phase: float = 0.0) -> float:
        """Time left until deadline k (+ ``phase`` periods), minus the spin [s] (>= 0)."""
        return max(self.deadline_ns(k, phase) - self.spin_ns - time.perf_counter_ns(), 0) / 1e9

    def wait(self, k: int, poll: Callable[[], object] | None = None) -> int:
        """Sleep then spin until deadline k; account the wake-up; return how many whole later
        periods were already missed (the caller skips those cycles)."""
        return self.account(self.sleep_until(self.deadline_ns(k), poll))

    def sleep_until(self, target: int, poll: Callable[[], object] | None = None) -> int:
        """Sleep then spin until ``target`` [ns, perf_counter]; return how late it woke [ns]
        (not accounted: an instant inside a cycle, e.g. the actuation phase)."""
        coarse = target - self.spin_ns - time.perf_counter_ns()
        if coarse > 0:
            time.sleep(coarse / 1e9)
        now = time.perf_counter_ns()
        while now < target:
            if poll is not None:
                poll()
            now = time.perf_counter_ns()
        return now - target

    def account(self, late_ns: int) -> int:
        """Book one wake-up ``late_ns`` after its deadline; returns whole periods missed."""
        if self.n_woken < self.lateness.size:
            self.lateness[self.n_woken] = late_ns
        self.n_woken += 1
        skipped = late_ns // self.period_ns
        if late_ns > self.late_after_ns:
            self.late += 1
        else:
            self.on_time += 1
        self.skipped += skipped
        return int(skipped)

    def slack(self, rows: RowRing | None = None) -> None:
        """The cycle's work is sent: now and then collect the young generation; write the
        stored rows once a batch is full (one syscall per batch, not per row)."""
        self.n_slack += 1
        if self.n_slack % GC_EVERY == 0:
            gc.collect(0)
        if rows is not None and rows.pending() >= DRAIN_BATCH:
            rows.drain(DRAIN_ROWS)

    # -- report ----------------------------------------------------------------------------
    @property
    def missed(self) -> int:
        """Deadline misses: late cycles plus skipped ones."""
        return self.late + self.skipped

    def lateness_ns(self) -> np.ndarray:
        """Wake-up lateness of every cycle that ran [ns] (a view, no copy)."""
        return self.lateness[: min(self.n_woken, self.lateness.size)]

    def stats(self) -> dict:
        """Cycle accounting for *_stats.json: counts and lateness percentiles [us]."""
        return {"on_time": self.on_time, "late": self.late, "skipped": self.skipped,
                "deadline_misses": self.missed, "late_after_us": self.late_after_ns / 1e3,
                "lateness": percentiles_us(self.lateness_ns())}


class RowRing:
    """Rows of floats stored in a preallocated array in the cycle, written to CSV in the slack.

    Parameters
    ----------
    path : the CSV file (header written at once, flushed per drain)
    columns : column names, in order
    capacity : rows kept before the oldest undrained row would be overwritten
    """

    def __init__(self, path: Path, columns: Iterable[str], capacity: int = 4096) -> None:
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.data = np.full((capacity, len(self.columns)), np.nan)
        self.written = self.stored = 0
        self.overwritten = 0  # rows lost because the ring was full (counted, reported)
        self.fh = open(path, "w", buffering=1 << 16, newline="")
        self.writer = csv.writer(self.fh)
        self.writer.writerow(self.columns)
        self.fh.flush()
        #: One row's text: every value by its repr (a float's never needs quotes), formatted
        #: by one ``%`` per row in C, not by a Python loop per value.
        self._line = ",".join(["%r"] * len(self.columns)) + "\r\n"

    def row(self, values: Mapping[str, float]) -> None:
        """Store one row (missing columns NaN, written empty); no I/O."""
        get = values.get  # one list into the slot: a numpy item assignment per column cost more
        self.data[self.stored % len(self.data)] = [get(c, NAN) for c in self.columns]
        self.stored += 1
        if self.stored - self.written > len(self.data):
            self.written += 1
            self.overwritten += 1

    def row_values(self, values: Sequence[float | None]) -> None:
        """Store one row given in column order (None: written empty); no I/O. For a loop that
        knows its columns: no mapping built and looked up per row."""
        self.data[self.stored % len(self.data)] = values  # numpy takes None as NaN
        self.stored += 1
        if self.stored - self.written > len(self.data):
            self.written += 1
            self.overwritten += 1

    def pending(self) -> int:
        """Rows stored and not yet written."""
        return self.stored - self.written

    def drain(self, max_rows: int | None = None) -> int:
        """Write up to ``max_rows`` stored rows (all if None); returns how many."""
        n = self.stored - self.written
        if max_rows is not None:
            n = min(n, max_rows)
        size, line = len(self.data), self._line
        first = self.written % size
        rows = self.data[first:first + n].tolist()  # Python floats: their repr is fast
        if first + n > size:  # the ring wrapped
            rows += self.data[:first + n - size].tolist()
        # the csv module's bytes without its per-field quoting test; NaN (a column the row
        # did not have) is written empty: "nan" is no part of any other float's repr
        self.fh.write("".join([line % tuple(row) for row in rows]).replace("nan", ""))
        self.written += n
        if n:
            self.fh.flush()
        return n

    def close(self) -> None:
        self.drain()
        self.fh.close()
