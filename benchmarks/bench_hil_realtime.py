"""Realtime HIL at 1 kHz for 10 s on the embedded transport (and vcan where the kernel has it):
deadline misses, lateness, round trip, commands on time / applied late / dropped stale -- next
to the bus's physical limit for the frames of one cycle (DBC frame sizes at 500 kbit/s and
1 Mbit/s). In the same run, for the ratios: the embedded transport with python-can-remote's own
server instead of the hub, and the hub without SCHED_FIFO.

Run: .venv/bin/python benchmarks/bench_hil_realtime.py [--duration S] [--only-default]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bridge import codec as cc
from bridge.check_config import CYCLE_FRAMES
from smc_hil import CONFIG_DIR


def bus_limit_us(codec: cc.Codec, bitrate: int) -> tuple[float, float]:
    """Wire time of one cycle's frames [us]: (no stuffing, worst-case stuffing)."""
    bits = [sum(cc.frame_bits(codec.frame(f).length, s) for f in CYCLE_FRAMES) for s in (0, 1)]
    return bits[0] / bitrate * 1e6, bits[1] / bitrate * 1e6


def run(config: Path, duration: float, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as out:
        subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(config),
                        "--out", out, "--duration", str(duration), *extra],
                       stderr=subprocess.DEVNULL)
        print(f"  exit codes: {(Path(out) / 'exit_codes.json').read_text().strip()}")
        return json.loads((Path(out) / "metrics.json").read_text())["timing"]


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--only-default", action="store_true", help="only realtime.toml as is")
    args = parser.parse_args()
    codec = cc.Codec()
    for bitrate in (500_000, 1_000_000):
        lo, hi = bus_limit_us(codec, bitrate)
        print(f"bus limit @{bitrate // 1000} kbit/s: {len(CYCLE_FRAMES)} frames/cycle = "
              f"{lo:.0f}-{hi:.0f} us per 1000 us cycle")
    realtime = CONFIG_DIR / "realtime.toml"
    runs = [("embedded hub", realtime, [])]
    if not args.only_default:
        runs += [("embedded can-remote", realtime, ["--set", "bus.embedded_server=can-remote"]),
                 ("embedded hub, no FIFO", realtime, ["--set", "timing.realtime_priority=0"])]
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from fixtures_vcan import host_has_vcan  # noqa: E402
    if host_has_vcan():
        same = ["timing.mode=realtime", "timing.command_max_age_cycles=2",
                "timing.realtime_priority=10", "watchdog.command_cycles=20",
                "watchdog.measurement_cycles=20"]  # as realtime.toml
        runs.append(("vcan", CONFIG_DIR / "vcan.toml", [a for i in same for a in ("--set", i)]))
    else:
        print("vcan: not available on this kernel (skipped)")
    p50 = {}
    for name, config, extra in runs:
        t = run(config, args.duration, extra)
        p50[name] = t["round_trip_us"]["p50_us"]
        print(f"{name}: cycles {t['cycles']}, deadline misses {t['deadline_misses']}, "
              f"lateness p50/p99/max {t['lateness_us']['p50_us']:.0f}/"
              f"{t['lateness_us']['p99_us']:.0f}/{t['lateness_us']['max_us']:.0f} us, "
              f"round trip p50/p99 {t['round_trip_us']['p50_us']:.0f}/"
              f"{t['round_trip_us']['p99_us']:.0f} us, commands {t['commands']}, "
              f"plant {t['plant_final_state']}")
    base = p50["embedded hub"]
    for name, value in p50.items():
        print(f"round trip p50 ratio {name} / embedded hub: {value / base:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
