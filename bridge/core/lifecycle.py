"""Shared machinery of the plant and controller processes: explicit life-cycle state tables,
an append-only event log, stop-on-signal and statistics. Realtime pacing and the OS settings
of a realtime process are :mod:`bridge.core.cycle_engine`; what a late *command* does is
:mod:`bridge.core.sync_policy`.
"""

from __future__ import annotations

import csv
import enum
import json
import signal
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import IO

import numpy as np

from smc_hil.errors import SmcHilError


class IllegalTransition(SmcHilError):
    """A life-cycle transition that the state table does not allow (a bug)."""


class Lifecycle:
    """An Enum state plus its allowed transitions; every change is written to the event log."""

    def __init__(self, table: Mapping[enum.Enum, Iterable[enum.Enum]], start: enum.Enum,
                 log: EventLog) -> None:
        self.table = {s: frozenset(t) for s, t in table.items()}
        self.state, self.log = start, log

    def to(self, new: enum.Enum, **why) -> bool:
        """Move to ``new``; False if already there; IllegalTransition if not allowed."""
        if new == self.state:
            return False
        if new not in self.table[self.state]:
            raise IllegalTransition(f"{self.state.name} -> {new.name} is not allowed")
        self.log.event("state", old=self.state.name, new=new.name, **why)
        self.state = new
        return True


class EventLog:
    """JSON lines, flushed per line (nothing lost if the process dies)."""

    def __init__(self, path: Path) -> None:
        self.fh: IO[str] = open(path, "w", buffering=1)

    def event(self, kind: str, **data) -> None:
        self.fh.write(json.dumps({"t_wall": time.time(), "event": kind, **data}) + "\n")

    def close(self) -> None:
        self.fh.close()


class RowLog:
    """CSV rows, flushed per line."""

    def __init__(self, path: Path, columns: Iterable[str]) -> None:
        self.columns = list(columns)
        self.fh = open(path, "w", buffering=1, newline="")
        self.writer = csv.writer(self.fh)
        self.writer.writerow(self.columns)

    def row(self, values: Mapping[str, float]) -> None:
        self.writer.writerow([repr(float(values[c])) if c in values else "" for c in self.columns])

    def close(self) -> None:
        self.fh.close()


class StopFlag:
    """Set by SIGTERM / SIGINT; the loops poll it once per cycle and shut down cleanly."""

    def __init__(self) -> None:
        self.reason: str | None = None
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handler)

    def _handler(self, signum, _frame) -> None:
        self.reason = signal.Signals(signum).name

    def __bool__(self) -> bool:
        return self.reason is not None


class DurationLog:
    """Per-cycle durations [ns] in constant memory, appended like a list: counts in bins of
    1/64 of an octave (the top 7 bits of the value: integer operations only, 64 bins per
    power of two up to 2^64 ns) and the exact max.

    A list of Python ints costs 40 B per sample: 144 MB per hour at 1 kHz for each timing
    series of a run. :func:`percentiles_us` of this gives p50 and p99 within 0.8 % (the
    middle of their bin) and the exact max.
    """

    def __init__(self) -> None:
        self.counts = [0] * (65 * _SUB_BINS)  # row: bit length 0-64, column: the next 6 bits
        self.max_ns = 0

    def append(self, ns: int) -> None:
        """Count one duration ``ns`` >= 0 [ns] (an int; about 0.3 us, in the cycle)."""
        bits = ns.bit_length()
        self.counts[(bits << 6) | (((ns << 7) >> bits) & 63)] += 1  # 0 ns: bin 0
        if ns > self.max_ns:
            self.max_ns = ns

    @property
    def n(self) -> int:
        """Samples counted."""
        return sum(self.counts)

    def __len__(self) -> int:
        return self.n

    def quantile_ns(self, q: float) -> float:
        """The sample at fraction ``q`` (0-1) of the sorted samples, to its bin's middle."""
        n = self.n
        rank, seen = q * (n - 1), 0
        for i, count in enumerate(self.counts):
            seen += count
            if seen > rank:
                bits, sub = divmod(i, _SUB_BINS)
                return 0.0 if bits == 0 else min((64 + sub + 0.5) * 2.0 ** (bits - 7),
                                                 float(self.max_ns))
        return float(self.max_ns)


_SUB_BINS = 64


def percentiles_us(samples_ns: Iterable[int] | DurationLog) -> dict[str, float | None]:
    """p50, p99 and max of samples [ns], in microseconds (None if there are none)."""
    if isinstance(samples_ns, DurationLog):
        if not samples_ns.n:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        return {"p50_us": samples_ns.quantile_ns(0.5) / 1e3,
                "p99_us": samples_ns.quantile_ns(0.99) / 1e3, "max_us": samples_ns.max_ns / 1e3}
    arr = np.asarray(list(samples_ns), dtype=float)
    if arr.size == 0:
        return {"p50_us": None, "p99_us": None, "max_us": None}
    return {"p50_us": float(np.percentile(arr, 50)) / 1e3,
            "p99_us": float(np.percentile(arr, 99)) / 1e3, "max_us": float(arr.max()) / 1e3}


def write_json(path: Path, data: Mapping) -> None:
    """Write ``data`` as indented JSON (replaced atomically)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
