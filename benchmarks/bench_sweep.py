"""Sweep engine cost: a 200-run sweep on a 2-worker LocalCluster against the same runs in one
process, measured in one run (ratios, so a shared machine's speed cancels out as far as it can).

  bare       200 x ``bridge.sim.simulate.simulate`` of the same points, serially in this process
  serial     the same 200 runs through the sweep's run code (``runner.run_batch``: scenario
             with overrides, closed loop, metrics, row), serially in this process
  parallel   ``run_sweep`` on a LocalCluster with ``--workers`` processes (started, and warmed
             up by one short run in each worker, before the clock starts; printed apart), Parquet parts written as tasks complete

Prints, from wall-clock times: parallel efficiency = serial / (workers x parallel) (aim >= 90 %
on 2 cores), the per-run overhead of the sweep against a bare simulate = workers x parallel /
bare - 1 (aim < 5 %) and the Dask cost per task. On a shared machine other processes take
cores away from one phase more than from another, so the same figures are also printed from
CPU time (this process and every cluster process, scheduler and nannies included), which
others' load barely changes, with the load average before and after.

Run: .venv/bin/python benchmarks/bench_sweep.py [--runs 200] [--workers 2] [--duration 2] [--rate 5000]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.sim.simulate import simulate  # noqa: E402
from bridge.sweep import runner  # noqa: E402
from bridge.sweep.engine import batches, open_client, payload_of, run_sweep, tasks_of  # noqa: E402
from bridge.sweep.spec import load_spec  # noqa: E402
from controller.scenario import load_scenario  # noqa: E402

SPEC = """
[sweep]
scenario = "cartesian"
controller = "suboptimal"
seed = 1
draws = 1
[fixed.scenario]
duration_s = {duration}
rate_hz = {rate}
[axes."suboptimal.V_M1"]
linspace = [40.0, 120.0, {runs}]
[criteria]
position_tol_m = 1e-3
force_tol_N = 0.1
reach_tol = [1e-2, 1e-2]
divergence_abs = 100.0
"""


def cpu_s() -> float:
    """CPU time [s] of this process and all its live descendants (the cluster's processes)."""
    import psutil
    me = psutil.Process()
    total = sum(me.cpu_times()[:2])
    for child in me.children(recursive=True):
        try:
            total += sum(child.cpu_times()[:2])
        except psutil.NoSuchProcess:
            pass
    return total


def warm_up() -> None:
    """One short closed loop: imports, first FMU load (a process's one-time cost, paid once
    per worker, not per run) before any clock starts."""
    simulate(load_scenario("cartesian", ["scenario.duration_s=0.05"]))


def bare(spec) -> tuple[float, float]:
    scenarios = [(load_scenario(spec.scenario, spec.overrides(r)), spec.controller_of(r))
                 for r in spec.runs()]
    warm_up()
    t0, c0 = time.perf_counter(), cpu_s()
    for sc, kind in scenarios:
        simulate(sc, kind)
    return time.perf_counter() - t0, cpu_s() - c0


def serial(spec) -> tuple[float, float]:
    payload, tasks = payload_of(spec), tasks_of(spec, set())
    t0, c0 = time.perf_counter(), cpu_s()
    rows = runner.run_batch(payload, tasks, spec.criteria)
    elapsed, cpu = time.perf_counter() - t0, cpu_s() - c0
    assert not [r["error"] for r in rows if r["error"]]
    return elapsed, cpu


def parallel(spec, workers: int, out: Path) -> tuple[float, float, float, int]:
    t0 = time.perf_counter()
    with open_client(None, workers) as client:     # the local cluster `smc-hil sweep` starts
        client.wait_for_workers(workers)
        client.run(warm_up)
        startup = time.perf_counter() - t0
        t1, c1 = time.perf_counter(), cpu_s()
        summary = run_sweep(spec, out, scheduler=client.scheduler.address, progress=False)
        elapsed, cpu = time.perf_counter() - t1, cpu_s() - c1
    assert summary.ran == spec.n_runs and summary.failed == 0
    return elapsed, cpu, startup, len(batches(spec, tasks_of(spec, set()), workers))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--rate", type=float, default=5000.0, help="control rate [Hz]")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(SPEC.format(duration=args.duration, rate=args.rate, runs=args.runs))
        spec = load_spec(path)
        load0 = os.getloadavg()[0]
        t_bare, c_bare = bare(spec)
        t_serial, c_serial = serial(spec)
        t_par, c_par, startup, n_tasks = parallel(spec, args.workers, Path(tmp) / "out")
        load1 = os.getloadavg()[0]
    n, w = spec.n_runs, args.workers
    print(f"{n} runs of {args.duration} s at {args.rate:g} Hz, {w} workers, {n_tasks} tasks")
    print(f"  bare simulate, serial   {t_bare:8.2f} s   {t_bare / n * 1e3:7.1f} ms/run")
    print(f"  sweep code, serial      {t_serial:8.2f} s   {t_serial / n * 1e3:7.1f} ms/run")
    print(f"  sweep on the cluster    {t_par:8.2f} s   {w * t_par / n * 1e3:7.1f} ms/run/worker"
          f"   (cluster start-up {startup:.1f} s, not counted)")
    print(f"parallel efficiency       {t_serial / (w * t_par):8.1%}   (aim >= 90 %)")
    print(f"overhead vs bare simulate {w * t_par / t_bare - 1:8.1%}   (aim < 5 %; sweep code "
          f"alone {t_serial / t_bare - 1:.1%})")
    print(f"Dask cost per task        {(w * t_par - t_serial) / n_tasks * 1e3:8.1f} ms")
    print(f"CPU time: bare {c_bare:.2f} s, sweep code {c_serial:.2f} s, cluster sweep {c_par:.2f} s"
          f" (all processes); load average {load0:.1f} before, {load1:.1f} after, "
          f"{os.cpu_count()} cores")
    print(f"  CPU overhead vs bare simulate {c_par / c_bare - 1:8.1%}   (sweep code alone "
          f"{c_serial / c_bare - 1:.1%})")
    print(f"  CPU efficiency (run work / cluster CPU) {c_serial / c_par:8.1%}   Dask CPU per task "
          f"{(c_par - c_serial) / n_tasks * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
