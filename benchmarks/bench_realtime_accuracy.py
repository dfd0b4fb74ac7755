"""The paper's accuracy over CAN (issue 21 item 7's benchmark; not a test).

For each rate (default 1, 2 and 5 kHz), ``--duration`` s (default 3) of the cartesian scenario:
- realtime HIL (``hil_configs/realtime.toml``, the embedded unix bus, ``bus.fd`` unless
  ``--classic``; FD at 1/5 Mbit/s, whose frames fit 5 kHz) at ``timing.actuation_phase`` =
  ``--phase`` (default: the config's), and at phase 1 (u_k from t_k+1, the realtime timing
  before the phase) unless ``--no-phase-1``;
- its exact prediction on the simulated clock: ``simulate`` with the codec's quantization at
  the same rate and phase (lockstep HIL equals it bit for bit,
  tests/system/test_actuation_phase_hil.py), and ``--coupling parallel`` for phase 1.
Each: max |s1| after 1 s [m/s]; realtime / prediction (target <= 2); the slope of log max |s1|
against log tau over the rates (the paper: O(tau^2); lockstep phase 0 gives 1.99); late
commands, deadline misses, round trip and the exit status of each HIL run; the load average
before each run. A rate whose run cannot hold (deadline misses, late commands) is reported as
measured. Writes ``--out``/accuracy.md (the table) and accuracy.png (the plot).

Run: .venv/bin/python benchmarks/bench_realtime_accuracy.py [--duration 3] [--phase P ...]
[--out runs/accuracy]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bridge.analysis.results import compute_metrics
from bridge.can import codec as cc
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.run_config import RunConfig, actuation_phase
from bridge.config.scenario import load_scenario
from bridge.sim.simulate import simulate
from smc_hil import CONFIG_DIR

REALTIME = CONFIG_DIR / "realtime.toml"
RATES_HZ = (1000.0, 2000.0, 5000.0)
#: Realtime may cost at most this factor over its exact prediction (issue 21 item 7).
TARGET_RATIO = 2.0


def hil(duration_s: float, sets: list[str]) -> dict:
    """One realtime `smc-hil hil` run: max |s1| after 1 s, timing, outcome, exit status."""
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as out:
        args = [a for s in sets for a in ("--set", s)]
        proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(REALTIME),
                               "--duration", str(duration_s), "--out", out, *args],
                              capture_output=True, text=True)
        path = Path(out) / "metrics.json"
        if not path.is_file():
            return {"error": proc.stderr.strip().splitlines()[-1:], "exit": proc.returncode,
                    "load": load}
        m = json.loads(path.read_text())
    t = m["timing"]
    return {"s1": m.get("max_abs_s1_after_1s"), "exit": proc.returncode, "load": load,
            "late": t.get("late_commands"), "misses": t.get("deadline_misses_by_side"),
            "cycles": t.get("cycles"), "round_trip": t.get("round_trip_us") or {},
            "status": m.get("outcome", {}).get("status")}


def predicted(rate_hz: float, duration_s: float, phase: float, fd: bool) -> float:
    """max |s1| after 1 s of ``simulate`` with the codec's quantization at ``phase`` (1: the
    parallel coupling, u_k from t_k+1)."""
    sets = [f"timing.rate_hz={rate_hz}", f"bus.fd={str(fd).lower()}"]
    cfg = load_hil_config(REALTIME, sets, duration_s)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    codec = cc.Codec(RunConfig.of(cfg).dbc_path, fd=fd)
    kwargs = {"coupling": "parallel"} if phase >= 1.0 else {"actuation_phase": phase}
    series, _ = simulate(scenario, quantize_meas=codec.quantize_measurement,
                         quantize_cmd=codec.quantize_command, **kwargs)
    return float(compute_metrics(series)["max_abs_s1_after_1s"])


def slope(rates: list[float], values: list[float | None]) -> float | None:
    """Least-squares slope of log max |s1| against log tau = log(1 / rate)."""
    pts = [(np.log(1.0 / r), np.log(v)) for r, v in zip(rates, values) if v]
    if len(pts) < 2:
        return None
    x, y = zip(*pts)
    return float(np.polyfit(x, y, 1)[0])


def fmt(v: float | None, spec: str = ".2e") -> str:
    return "-" if v is None else format(v, spec)


def row(rate: float, phase: float, rt: dict, pred: float) -> str:
    ratio = rt["s1"] / pred if rt.get("s1") else None
    rtt = rt.get("round_trip", {})
    return (f"| {rate / 1000:g} kHz | {phase:g} | {fmt(rt.get('s1'))} | {fmt(pred)} | "
            f"{fmt(ratio, '.2f')} | {rt.get('late', '-')} of {rt.get('cycles', '-')} | "
            f"{rt.get('misses', '-')} | {fmt(rtt.get('p50_us'), '.0f')}/{fmt(rtt.get('p99_us'), '.0f')} | "
            f"{rt.get('status', rt.get('error'))} ({rt['exit']}) | {rt['load']:.1f} |")


HEADER = ("| rate | phase | realtime max \\|s1\\| after 1 s [m/s] | simulate (exact prediction) | "
          "ratio | late commands | deadline misses | round trip p50/p99 [us] | outcome (exit) | "
          "load |\n|---|---|---|---|---|---|---|---|---|---|")


def plot(path: Path, rates: list[float], series: dict[str, list[float | None]]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    tau_ms = [1e3 / r for r in rates]
    for name, values in series.items():
        pts = [(t, v) for t, v in zip(tau_ms, values) if v]
        if pts:
            style = "o-" if "realtime" in name else "k:" if "phase 0 " in name else "s--"
            ax.loglog(*zip(*pts), style, label=name)
    ax.set_xlabel("tau = control period [ms]")
    ax.set_ylabel("max |s1| after 1 s [m/s]")
    ax.set_title("cartesian over CAN: realtime HIL against its exact prediction")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=3.0, help="seconds per run")
    parser.add_argument("--rates", type=float, nargs="+", default=list(RATES_HZ), metavar="HZ")
    parser.add_argument("--phase", type=float, nargs="+", default=None, metavar="P",
                        help="timing.actuation_phase: one for every rate, or one per rate "
                             "(default: realtime.toml's)")
    parser.add_argument("--classic", action="store_true", help="classic CAN frames (default FD)")
    parser.add_argument("--no-phase-1", action="store_true", help="skip the phase-1 runs")
    parser.add_argument("--out", default="runs/accuracy", help="folder for accuracy.md/.png")
    args = parser.parse_args()
    started = time.monotonic()
    fd = not args.classic
    chosen = args.phase or [actuation_phase(load_hil_config(REALTIME)["timing"])]
    if len(chosen) not in (1, len(args.rates)):
        parser.error("--phase: one value, or one per rate")
    chosen = chosen * len(args.rates) if len(chosen) == 1 else chosen
    runs = [tuple(chosen)] + ([] if args.no_phase_1 or min(chosen) >= 1.0
                              else [(1.0,) * len(args.rates)])
    lines, series, ratios = [HEADER], {}, []
    for per_rate in runs:
        rt_s1, pred_s1 = [], []
        label = "/".join(f"{p:g}" for p in dict.fromkeys(per_rate))
        for rate, p in zip(args.rates, per_rate):
            sets = [f"timing.rate_hz={rate:g}", f"timing.actuation_phase={p:g}",
                    f"bus.fd={str(fd).lower()}"] + (["bus.data_bitrate=5000000"] if fd else [])
            rt = hil(args.duration, sets)
            pred = predicted(rate, args.duration, p, fd)
            lines.append(row(rate, p, rt, pred))
            print(lines[-1], flush=True)
            rt_s1.append(rt.get("s1"))
            pred_s1.append(pred)
            if per_rate is runs[0] and rt.get("s1"):
                ratios.append(rt["s1"] / pred)
        series[f"realtime, phase {label}"] = rt_s1
        series[f"simulate, phase {label}" + (" (parallel)" if label == "1" else "")] = pred_s1
        lines.append(f"| slope vs tau, phase {label} | | {fmt(slope(args.rates, rt_s1), '.2f')} | "
                     f"{fmt(slope(args.rates, pred_s1), '.2f')} | | | | | | |")
        print(lines[-1], flush=True)
    at_zero = [predicted(rate, args.duration, 0.0, fd) for rate in args.rates]
    series["simulate, phase 0 (lockstep before the phase)"] = at_zero
    lines.append("| simulate, phase 0 | 0 | - | " + " / ".join(fmt(v) for v in at_zero)
                 + f" (slope {fmt(slope(args.rates, at_zero), '.2f')}) | | | | | | |")
    print(lines[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "accuracy.md").write_text("\n".join(lines) + "\n")
    plot(out / "accuracy.png", args.rates, series)
    worst = max(ratios) if ratios else None
    ok = worst is not None and worst <= TARGET_RATIO and len(ratios) == len(args.rates)
    print(f"target: realtime max |s1| after 1 s within {TARGET_RATIO:g}x of its prediction at "
          f"phase {'/'.join(f'{p:g}' for p in chosen)} at every rate: worst {fmt(worst, '.2f')} "
          f"-> {'met' if ok else 'MISSED'}")
    print(f"wrote {out}/accuracy.md, accuracy.png; benchmark wall time "
          f"{time.monotonic() - started:.0f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
