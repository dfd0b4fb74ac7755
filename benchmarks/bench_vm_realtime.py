"""The realtime HIL rows inside the QEMU VM over a real SocketCAN vcan0, each against the same
VM's floor, in one sitting (issue 21 item 6; a benchmark, not a test).

This machine's kernel has no SocketCAN, so the script boots the Debian kernel of the vcan tests
once (tests/vm/launcher.py: virtme-ng, TCG -- no KVM) and runs itself inside with ``--inside``.
Python under TCG is 20-30x slower than on the host, so the rows run at a rate TCG sustains
(``--rate``, default 200 Hz) and every figure is read as a ratio to the VM's own floor:
- the floor: bench_hil_realtime's bare pacing loop (realtime.toml's spin and SCHED_FIFO, empty
  cycles) at the rate -- the reference for deadline misses and lateness -- and bench_transport's
  os.pipe ping-pong paced at the rate (2 frames out, 1 back between two processes, no CAN) -- the
  reference for the round trip and for the cycle's CPU (its pinger's CPU per round trip);
- smc-dbc classic realtime (realtime.toml) over socketcan vcan0 -- the raw path of
  bridge/can/raw_frames.py, recvmsg with the kernel stamp -- and over the embedded unix_dgram bus,
  ``--repeats`` (default 3) interleaved runs of ``--duration`` s (default 10), medians;
- CiA 402 realtime (cia402-sim.toml, SYNC from the master's loop) over vcan0 and over the
  embedded bus as configured, one run each (``--cia402 vcan``: over vcan0 only; ``none``);
- lockstep over socketcan vcan0 (vcan.toml at the rate, ``--lockstep-s`` s of simulated time)
  compared with ``simulate`` (the codec's quantization) sample by sample, bit for bit.
The guest writes everything to DIR/rows.json as it goes (DIR: ``--out``, default build/vm-bench),
the host prints the table with the host's load average over the VM's life. Exit 1 if a row
produced no metrics, lockstep differs from simulate, or the VM did not finish.

Run: .venv/bin/python benchmarks/bench_vm_realtime.py [--rate HZ] [--duration S] [--repeats N]
     [--lockstep-s S] [--cia402 both|vcan|none] [--out DIR] [--vm-timeout S]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from bench_hil_realtime import REALTIME, floor, hil, line, median_run
from bench_transport import ping_pong

from bridge.can.codec import Codec
from bridge.config.hil_config import load_hil_config, scenario_overrides
from bridge.config.run_config import RunConfig
from bridge.config.scenario import load_scenario
from bridge.sim.simulate import simulate
from smc_hil import CONFIG_DIR, REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "tests"))
from vm import launcher  # noqa: I001 -- the VM tooling lives with the tests that use it

VCAN = "vcan0"
VCAN_CONFIG = CONFIG_DIR / "vcan.toml"
CIA402 = CONFIG_DIR / "cia402-sim.toml"
SOCKETCAN = ["bus.transport=socketcan", f"bus.channel={VCAN}"]
#: The CiA 402 heartbeat supervision of the in-VM vcan test (whole-VM stalls of seconds are
#: seen under TCG): these rows are about SYNC timing, not heartbeats.
CIA402_VM = ["timing.mode=realtime", "cia402.heartbeat_timeout_s=60",
             "cia402.master_heartbeat_timeout_ms=60000"]
#: Deadline misses allowed beyond the floor's, as a fraction of the cycles (bench_hil_realtime's
#: allowance for its faster rows).
MISS_ALLOWANCE = 1e-3
#: Length of one ladder run [s] (at most ``--duration``).
LADDER_RUN_S = 5.0
#: Exit statuses of a run that kept its rate: ok, deadlines missed (judged here against the
#: floor), goals not met.
OK_EXITS = (0, 5, 6)
#: The guest's clock at import: its progress lines count from here [s].
GUEST_T0 = time.monotonic()
#: Host load average sampling period while the VM runs [s].
LOAD_SAMPLE_S = 5.0
#: Columns compared bit for bit in the lockstep check: plant.csv, controller.csv.
PLANT_COLUMNS, CONTROLLER_COLUMNS = ("q1", "q1_dot", "lambda"), ("s1", "s2", "q1_ref", "lambda_ref")


def smc_rows(rate_hz: float) -> dict[str, tuple[Path, list[str]]]:
    """The interleaved rows: name -> (config, --set values)."""
    at_rate = [f"timing.rate_hz={rate_hz:g}"]
    return {"smc-dbc classic, socketcan vcan0 (raw)": (REALTIME, [*at_rate, *SOCKETCAN]),
            "smc-dbc classic, embedded unix_dgram": (REALTIME, at_rate)}


def cia402_rows(rate_hz: float, embedded: bool) -> dict[str, tuple[Path, list[str]]]:
    """CiA 402 rows, one run each: over vcan0 and (``embedded``) over the embedded bus as
    configured; the TPDO window is the period (the config's 50 ms is longer than a period at
    these rates)."""
    at_rate = [f"timing.rate_hz={rate_hz:g}", f"cia402.tpdo_window_s={1 / rate_hz:g}", *CIA402_VM]
    rows = {"cia402 (loop SYNC), socketcan vcan0": (CIA402, [*at_rate, *SOCKETCAN])}
    if embedded:
        rows["cia402 (loop SYNC), embedded (as configured)"] = (CIA402, at_rate)
    return rows


# ------------------------------------------------------------------- inside the guest

def inside(args: argparse.Namespace) -> int:
    """Run every row in this (guest) machine and write them to ``args.out``."""
    out: dict = {"vm": {"cpus": os.cpu_count(), "kernel": platform.release(),
                        "python": platform.python_version()},
                 "rate_hz": args.rate, "duration_s": args.duration, "repeats": args.repeats,
                 "rows": {}, "runs": {}}
    save = lambda: args.out.write_text(json.dumps(out, indent=1))  # noqa: E731
    started = time.monotonic()
    rows = smc_rows(args.rate)
    floors, pipes, loads = [], [], []
    runs: dict[str, list[dict]] = {name: [] for name in rows}
    n = round(args.duration * args.rate)
    for _ in range(args.repeats):  # interleaved: each repeat runs every row once
        say("floor: pacing loop, os.pipe ping-pong")
        floors.append(floor(args.duration, args.rate))
        pipes.append(ping_pong("pipe", n, 1 / args.rate))
        out["floor"], out["pipe"] = _median_floor(floors), _median_pipe(pipes)
        for name, (config, sets) in rows.items():
            runs[name].append(run_row(name, config, args.duration, sets, args.run_timeout))
            loads.append(os.getloadavg()[0])
            out["runs"] = runs
            out["rows"] = {row: median_run(rs) for row, rs in runs.items() if rs}
            save()  # a VM killed at its time limit still leaves the rows it ran
    say(f"lockstep over vcan0, {args.lockstep_s:g} s at {args.rate:g} Hz")
    out["lockstep"] = lockstep(args.rate, args.lockstep_s, args.run_timeout)
    say(f"lockstep: {json.dumps(out['lockstep'])}")
    save()
    if args.cia402 != "none":
        for name, (config, sets) in cia402_rows(args.rate, args.cia402 == "both").items():
            out["rows"][name] = run_row(name, config, args.duration, sets, args.run_timeout)
            save()
    out["ladder"] = ladder(args.ladder, min(args.duration, LADDER_RUN_S), save, out, args.run_timeout)
    out["guest_load"] = loads
    out["guest_wall_s"] = time.monotonic() - started
    save()
    failed = [name for name, t in out["rows"].items() if "error" in t]
    return 1 if failed or not out["lockstep"].get("identical") else 0


def ladder(rates_hz: list[float], run_s: float, save, out: dict, timeout_s: float) -> list[dict]:
    """smc-dbc classic over vcan0 at each rate in order, one run each beside a floor run at that
    rate, until one does not hold."""
    steps = out.setdefault("ladder", [])
    for rate in rates_hz:
        fl = floor(run_s, rate)
        t = run_row(f"ladder @ {rate:g} Hz", REALTIME, run_s, [f"timing.rate_hz={rate:g}", *SOCKETCAN], timeout_s)
        steps.append({"rate_hz": rate, "run_s": run_s, "floor": fl, "row": t,
                      "holds": deadlines_hold(t, fl["deadline_misses"] / round(run_s * rate))})
        save()
        if not steps[-1]["holds"]:
            break
    return steps


def run_row(name: str, config: Path, duration_s: float, sets: list[str], timeout_s: float) -> dict:
    """One hil run of a row, its start and end logged (the guest's inner.log shows progress)."""
    say(f"{name}: start")
    t = hil(config, duration_s, sets, timeout_s=timeout_s)
    say(f"{name}: exit {t.get('exit')}{', ' + str(t['error']) if 'error' in t else ''}"
        f", start-up {t.get('startup_s', float('nan')):.0f} s")
    return t


def say(text: str) -> None:
    print(f"[guest {time.monotonic() - GUEST_T0:6.0f} s] {text}", flush=True)


def _median_floor(runs: list[dict]) -> dict:
    return {"deadline_misses": statistics.median(r["deadline_misses"] for r in runs),
            "lateness": {q: statistics.median(r["lateness"][q] for r in runs)
                         for q in ("p50_us", "p99_us", "max_us")}}


def _median_pipe(runs: list[dict]) -> dict:
    keys = ("rtt_p50_us", "rtt_p99_us", "ping_cpu_per_frame_us")
    return {k: statistics.median(r[k] for r in runs) for k in keys}


def lockstep(rate_hz: float, duration_s: float, timeout_s: float) -> dict:
    """``hil`` with vcan.toml at ``rate_hz`` for ``duration_s`` (socketcan, the raw path)
    against ``simulate`` with the codec's quantization: samples compared bit for bit."""
    sets = [f"timing.rate_hz={rate_hz:g}", f"bus.channel={VCAN}"]
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp)
        started = time.monotonic()
        try:
            proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--config", str(VCAN_CONFIG),
                                   "--duration", str(duration_s), "--out", str(run_dir),
                                   *[a for s in sets for a in ("--set", s)]],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return {"rate_hz": rate_hz, "duration_s": duration_s, "exit": None, "wall_s": timeout_s,
                    "identical": False, "error": f"not finished within {timeout_s:g} s"}
        wall_s = time.monotonic() - started
        result = {"rate_hz": rate_hz, "duration_s": duration_s, "exit": proc.returncode,
                  "wall_s": wall_s}
        if not (run_dir / "plant.csv").is_file():
            return {**result, "identical": False, "error": proc.stderr.strip().splitlines()[-3:]}
        return {**result, **compare_with_simulate(run_dir, sets, duration_s)}


def compare_with_simulate(run_dir: Path, sets: list[str], duration_s: float) -> dict:
    """Samples of the run's plant.csv/controller.csv that differ from ``simulate`` (the same
    config, --set values and duration, the codec's quantization), per column."""
    cfg = load_hil_config(str(VCAN_CONFIG), sets, duration_s)
    codec = Codec(RunConfig.of(cfg).dbc_path)
    ref, _meta = simulate(load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg)),
                          quantize_meas=codec.quantize_measurement, quantize_cmd=codec.quantize_command)
    plant, ctrl = _csv_columns(run_dir / "plant.csv"), _csv_columns(run_dir / "controller.csv")
    samples = len(ref["time"])
    if len(plant["q1"]) != samples or len(ctrl["s1"]) != samples:
        return {"identical": False, "samples": samples,
                "error": f"rows: plant {len(plant['q1'])}, controller {len(ctrl['s1'])}, simulate {samples}"}
    differ = {name: int(np.sum(plant[name] != ref[name])) for name in PLANT_COLUMNS}
    differ |= {name: int(np.sum(ctrl[name] != ref[name])) for name in CONTROLLER_COLUMNS}
    for name in ("u1", "u2"):  # applied by the plant over [t_k, t_k+1), k < N
        differ[name] = int(np.sum(plant[f"{name}_applied"][:-1] != ref[name][:-1]))
    return {"identical": not any(differ.values()), "samples": samples, "differing_samples": differ}


def _csv_columns(path: Path) -> dict:
    """The CSV's columns as float arrays (empty cells NaN)."""
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    names = rows[0].keys() if rows else ()
    return {name: np.array([float(r[name]) if r[name] else np.nan for r in rows]) for name in names}


# ---------------------------------------------------------------------- on the host

def on_host(args: argparse.Namespace) -> int:
    """Boot the VM once, run this script inside it, print what it measured."""
    out_dir = args.out.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    rows_json = out_dir / "rows.json"
    rows_json.unlink(missing_ok=True)
    argv = [launcher.guest_python(), str(Path(__file__).resolve()), "--inside", "--out", str(rows_json),
            "--rate", str(args.rate), "--duration", str(args.duration), "--repeats", str(args.repeats),
            "--lockstep-s", str(args.lockstep_s), "--run-timeout", str(args.run_timeout),
            "--ladder", ",".join(f"{r:g}" for r in args.ladder), "--cia402", args.cia402]
    loads, stop = [os.getloadavg()[0]], threading.Event()
    sampler = threading.Thread(target=_sample_load, args=(loads, stop), daemon=True)
    sampler.start()
    try:
        result = launcher.run_command_in_vm(out_dir, argv, timeout_s=args.vm_timeout)
    except launcher.VmUnavailable as exc:
        print(f"bench_vm_realtime: the VM cannot start here: {exc}", file=sys.stderr)
        return 2
    except TimeoutError as exc:
        print(f"bench_vm_realtime: {exc}", file=sys.stderr)
        result = None
    finally:
        stop.set()
        sampler.join()
    if not rows_json.is_file():
        print(f"bench_vm_realtime: the guest wrote no rows; see {out_dir}/inner.log", file=sys.stderr)
        return 1
    report(json.loads(rows_json.read_text()), loads, result)
    if result is None or result.exit_status != 0:
        print(f"guest exit status {None if result is None else result.exit_status} "
              f"(log {out_dir / 'inner.log'})")
        return 1
    return 0


def _sample_load(loads: list[float], stop: threading.Event) -> None:
    while not stop.wait(LOAD_SAMPLE_S):
        loads.append(os.getloadavg()[0])


def report(data: dict, host_loads: list[float], result) -> None:
    """The rows of one VM sitting, each beside the VM's floor."""
    rate, n = data["rate_hz"], round(data["duration_s"] * data["rate_hz"])
    fl, pipe = data.get("floor"), data.get("pipe")
    vm = data["vm"]
    print(f"VM: QEMU TCG (no KVM), {vm['cpus']} vCPUs, kernel {vm['kernel']}, Python {vm['python']}; "
          f"rows at {rate:g} Hz, {data['duration_s']:g} s runs, medians of {data['repeats']} interleaved")
    if fl is None or pipe is None:
        print("floor: not measured (the guest stopped before it)")
        return
    print(f"floor (bare pacing loop, realtime.toml settings, {rate:g} Hz): misses {fl['deadline_misses']:g} of "
          f"{n}, lateness p50/p99 {fl['lateness']['p50_us']:.0f}/{fl['lateness']['p99_us']:.0f} us")
    cpu_rt = 3 * pipe["ping_cpu_per_frame_us"]
    print(f"floor (os.pipe ping-pong, 2 frames out 1 back, paced {rate:g} Hz): round trip p50/p99 "
          f"{pipe['rtt_p50_us']:.0f}/{pipe['rtt_p99_us']:.0f} us, pinger CPU per round trip {cpu_rt:.0f} us")
    for name, t in data["rows"].items():
        ok = deadlines_hold(t, fl["deadline_misses"] / n)
        print(f"{line(name, t)} -> deadlines {'hold' if ok else 'do not hold'}")
        if "error" not in t:
            print(f"    / floor: {ratios(t, fl, pipe, cpu_rt)}")
    _socketcan_over_embedded(data["rows"])
    _lockstep_line(data.get("lockstep"))
    _ladder_lines(data.get("ladder") or [])
    guest = data.get("guest_load") or [float("nan")]
    print(f"load average (1 min): host during the VM min {min(host_loads):.1f}, median "
          f"{statistics.median(host_loads):.1f}, max {max(host_loads):.1f} (2 cores); guest during the "
          f"rows median {statistics.median(guest):.1f} ({vm['cpus']} vCPUs)")
    if result is not None:
        print(f"VM: boot {result.boot_s:.0f} s, guest run {result.inner_s:.0f} s, whole VM {result.total_s:.0f} s "
              f"({result.root_mode} root)")


def deadlines_hold(t: dict, floor_misses_fraction: float) -> bool:
    """The rate is sustained: the run did not go safe or stop short (exit 0, 5 or 6: ok,
    deadlines, goals -- a short run at a low rate may not converge) and its deadline misses
    are within the floor's + MISS_ALLOWANCE of the cycles on every side."""
    if "error" in t or not t.get("cycles_by_side") or max(t.get("exits", [t.get("exit")])) not in OK_EXITS:
        return False
    return all(t["deadline_misses_by_side"][s] <= (floor_misses_fraction + MISS_ALLOWANCE) * n
               for s, n in t["cycles_by_side"].items())


def ratios(t: dict, fl: dict, pipe: dict, cpu_rt_us: float) -> str:
    """A row's figures as multiples of the floor's: lateness p99 against the pacing loop's,
    round trip against the pipe's, the cycle's CPU against the pipe pinger's CPU per round trip
    (smc-dbc: the controller's cycle, receive to send; CiA 402: the master's cycle, SYNC to
    RPDOs sent, its pacing excluded, and the round trip SYNC to the last TPDO)."""
    div = lambda a, b: "-" if a is None or not b else f"{a / b:.2f}x"  # noqa: E731
    sync = t.get("cia402_sync") or {}
    lat = (sync.get("sync_lateness_us") if sync else t.get("lateness_us")) or {}
    rt = (sync.get("round_trip_us") if sync else t.get("round_trip_us")) or {}
    cpu = (sync.get("master_cycle_cpu_us") if sync else t.get("controller_cycle_cpu_us")) or {}
    misses = sum((t.get("deadline_misses_by_side") or {}).values())
    return (f"misses {misses:g} against {fl['deadline_misses']:g}, lateness p99 "
            f"{div(lat.get('p99_us'), fl['lateness']['p99_us'])}, round trip p50/p99 "
            f"{_us(rt, 'p50_us')}/{_us(rt, 'p99_us')} us = "
            f"{div(rt.get('p50_us'), pipe['rtt_p50_us'])}/{div(rt.get('p99_us'), pipe['rtt_p99_us'])}, "
            f"{'master' if sync else 'controller'} cycle CPU p50 {_us(cpu, 'p50_us')} us = "
            f"{div(cpu.get('p50_us'), cpu_rt_us)}")


def _us(d: dict, q: str) -> str:
    return "-" if d.get(q) is None else f"{d[q]:.0f}"


def _socketcan_over_embedded(rows: dict) -> None:
    can_row, emb = rows.get("smc-dbc classic, socketcan vcan0 (raw)"), rows.get("smc-dbc classic, embedded unix_dgram")
    if not can_row or not emb or "error" in can_row or "error" in emb:
        return
    get = lambda t, k, q: (t.get(k) or {}).get(q)  # noqa: E731
    parts = []
    for key, q, label in (("round_trip_us", "p50_us", "round trip p50"), ("round_trip_us", "p99_us", "p99"),
                          ("controller_cycle_cpu_us", "p50_us", "controller cycle CPU p50")):
        a, b = get(can_row, key, q), get(emb, key, q)
        parts.append(f"{label} {a / b:.2f}" if a and b else f"{label} -")
    print("smc-dbc socketcan / embedded: " + ", ".join(parts))


def _lockstep_line(ls: dict | None) -> None:
    if ls is None:
        print("lockstep over socketcan vcan0 (raw): not run (the guest stopped before it)")
        return
    head = (f"lockstep over socketcan vcan0 (raw), vcan.toml at {ls['rate_hz']:g} Hz, {ls['duration_s']:g} s: "
            f"exit {ls['exit']}, {ls['wall_s']:.0f} s in the VM")
    if "error" in ls:
        print(f"{head}; not compared: {ls['error']} -> FAILED")
        return
    verdict = "bit-identical to simulate" if ls["identical"] else f"DIFFERS from simulate {ls['differing_samples']}"
    print(f"{head}; {ls['samples']} samples per column, {verdict}")


def _ladder_lines(steps: list[dict]) -> None:
    for step in steps:
        fl, name = step["floor"], f"ladder: smc-dbc classic, socketcan vcan0 @ {step['rate_hz']:g} Hz"
        print(f"{line(name, step['row'])}"
              f" -> deadlines {'hold' if step['holds'] else 'do not hold'} (floor misses {fl['deadline_misses']}, "
              f"lateness p99 {fl['lateness']['p99_us']:.0f} us)")
    held = [s["rate_hz"] for s in steps if s["holds"]]
    if steps:
        print(f"highest rate whose deadlines hold (smc-dbc classic, socketcan vcan0, one run each): "
              f"{max(held) if held else None} Hz")


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rate", type=float, default=200.0, help="control rate of every row [Hz]")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per realtime run")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved runs per smc-dbc row")
    parser.add_argument("--lockstep-s", type=float, default=1.0, help="simulated seconds of the lockstep check")
    parser.add_argument("--ladder", type=lambda text: [float(r) for r in text.split(",") if r], default=[],
                        help="rates [Hz], e.g. 100,150,200,250: smc-dbc over vcan0 at each, one run, until one "
                             "does not hold")
    parser.add_argument("--cia402", choices=("both", "vcan", "none"), default="both",
                        help="CiA 402 rows: over vcan0 and embedded, over vcan0 only, none")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "build" / "vm-bench", help="results directory")
    parser.add_argument("--run-timeout", type=float, default=600.0,
                        help="bound on one hil run in the guest [s] (then SIGTERM)")
    parser.add_argument("--vm-timeout", type=float, default=1800.0, help="bound on the VM's whole life [s]")
    parser.add_argument("--inside", action="store_true", help=argparse.SUPPRESS)  # the guest's half
    args = parser.parse_args()
    return inside(args) if args.inside else on_host(args)


if __name__ == "__main__":
    sys.exit(main())
