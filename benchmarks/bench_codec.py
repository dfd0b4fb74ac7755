"""Codec cost of one control cycle: cantools (the reference) against the compiled fast path.

One cycle = the plant encodes its per-cycle frames (E2E counter and CRC included), the
controller decodes and E2E-checks them, encodes the command, the plant decodes it -- every frame
of ``smc-hil check-config``'s bus-load line, classic (3 frames) and FD (2 frames) layout. Both paths run interleaved in
one process, best of several rounds; the ratio is what counts (this machine is shared).

Run: .venv/bin/python benchmarks/bench_codec.py [--cycles N] [--rounds R]
"""

from __future__ import annotations

import argparse
import time

from bridge.can import codec as cc

#: Plausible values of every payload signal (mid-range, not clamped).
VALUES = {"q1": 1.2345678, "q1_dot": -0.3456789, "lambda": 6.0123456, "u1": 2.5, "u2": -1.25,
          "cycle_index": 12345, "echo_code": 0, "echo_counter": 17}


def one_path(codec: cc.Codec, frames: list[str], cycles: int, fast: bool) -> float:
    """Mean cost of one cycle [us]: encode every frame, then decode it (expected counter k)."""
    heads = [n for n in frames if n not in codec._extension_names()]
    out: dict = {}
    start = time.perf_counter_ns()
    for k in range(cycles):
        for name in heads:
            if fast:
                for msg in codec.encode_pdu(name, VALUES, k):
                    got = codec.decode_into(msg, out, k)
            else:
                for msg in codec.reference_encode_pdu(name, VALUES, k):
                    got = (codec.reference_decode(msg, k) or ("",))[0]
            assert got == name
    return (time.perf_counter_ns() - start) / cycles / 1e3


def bench(fd: bool, cycles: int, rounds: int) -> None:
    codec = cc.Codec(fd=fd)
    frames = list(codec.cycle_frames())
    best = {True: float("inf"), False: float("inf")}
    for _ in range(rounds):
        for fast in (False, True):
            codec.reset()
            best[fast] = min(best[fast], one_path(codec, frames, cycles, fast))
    print(f"{'FD' if fd else 'classic'} ({len(frames)} frames: {', '.join(frames)}): "
          f"cantools {best[False]:.1f} us/cycle, fast path {best[True]:.1f} us/cycle, "
          f"ratio {best[False] / best[True]:.1f}x")


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cycles", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    for fd in (False, True):
        bench(fd, args.cycles, args.rounds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
