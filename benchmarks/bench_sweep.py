"""Sweep engine cost: a 200-run sweep on a 2-worker LocalCluster against the same runs in one
process, measured in one run (ratios, so a shared machine's speed cancels out as far as it can).

  bare       200 x ``bridge.sim.simulate.simulate`` of the same points, serially in this process
  serial     the same 200 runs through the sweep's run code (``runner.run_batch``: scenario
             with overrides, closed loop, metrics, row), serially in this process
  floor      the machine's own parallel floor: ``--workers`` plain processes (multiprocessing,
             no Dask) each running its share of the bare runs at once (shared L3 cache, memory
             bus, the hypervisor): a run's slowdown there is the cores', not Dask's
  parallel   ``run_sweep`` on a LocalCluster with ``--workers`` processes (started, and warmed
             up by one short run in each worker, before the clock starts; printed apart), Parquet
             parts written as tasks complete

Prints, from wall-clock times: parallel efficiency = serial / (workers x parallel) (aim >= 90 %
on 2 cores), the per-run overhead of the sweep against a bare simulate = workers x parallel /
bare - 1 (aim < 5 %) and the Dask cost per task, each also against the floor of the plain
processes (efficiency / the floor's efficiency; the cluster's wall time / the floor's). Where the
cluster's time goes: the workers' idle time at the end (the tail: first worker done to last), and
Dask's CPU apart from the runs' (the rows' ``cpu_s``, the run thread's CPU time, subtracted from
the cluster's CPU: a run slowed by a shared core also takes more CPU). On a shared machine other processes take
cores away from one phase more than from another, so the same figures are also printed from
CPU time (this process and every cluster process, scheduler and nannies included), which
others' load barely changes, with the load average before and after.

``--loop`` picks the closed loop of all three (default ``compiled``: bridge/sim/compiled_loop.py;
``python``: the reference loop); ``--study monte-carlo`` draws masses m1, m2, friction mu (=
mu_s) and V_M1, V_M2 at random instead of the V_M1 grid; ``--cluster-only`` skips bare and
serial (a 10 000-run study) and prints the cluster's throughput alone. Every variant prints
runs per second per worker and the workers' memory (RSS now and peak) after the sweep.

The aims of issue 19 close the output, each as met or MISSED (the exit status is 1 if any is
missed): parallel efficiency >= 90 %; the overhead < 5 % three ways -- wall time against bare
``simulate`` serially (the issue's "against the same runs serial": it includes the 2-core floor,
which no scheduler can beat), wall time against the two plain processes (what Dask and the
sweep's code add to the machine's floor) and the CPU time of all processes against bare; with
``--task-cost``, Dask's fixed cost per task < 5 ms CPU.

Run: .venv/bin/python benchmarks/bench_sweep.py [--runs 200] [--workers 2] [--duration 2] [--rate 5000]
     [--loop compiled|python] [--study grid|monte-carlo] [--cluster-only] [--task-cost N]
     [--tree DIR]
``--task-cost N [--repeat R]`` measures Dask's fixed cost per task alone (N tasks of one 10-step
run, R rounds on one cluster, medians), beside Dask's own floor (N no-op tasks).
``--task-cost N --collect-ab [--repeat R]`` sweeps N such tasks on one cluster with the client's
gather interval (``collect_interval_s``) 0 and engine.toml's, alternated R times.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path


def _tree() -> Path:
    """The source tree whose code is measured: ``--tree DIR`` (e.g. the code before a change,
    ``git archive BASE | tar -x -C DIR``), else this one. Read before the imports below; the
    worker processes (spawned) inherit this process's ``sys.path``."""
    argv = sys.argv[1:]
    return Path(argv[argv.index("--tree") + 1]).resolve() if "--tree" in argv[:-1] else \
        Path(__file__).resolve().parents[1]


sys.path.insert(0, str(_tree()))

from bridge.config.scenario import load_scenario  # noqa: E402
from bridge.sim import compiled_loop  # noqa: E402
from bridge.sim.compiled_loop import make_loop  # noqa: E402
from bridge.sim.simulate import simulate  # noqa: E402
from bridge.sweep import runner  # noqa: E402
from bridge.sweep.engine import (  # noqa: E402
    batches,
    open_client,
    payload_of,
    read_results,
    run_sweep,
    tasks_of,
)
from bridge.sweep.spec import ENGINE_DEFAULTS, load_spec  # noqa: E402
from smc_hil.config import load_toml  # noqa: E402

SPEC = """
[sweep]
scenario = "cartesian"
controller = "suboptimal"
seed = 1
draws = {draws}
[fixed.scenario]
duration_s = {duration}
rate_hz = {rate}
{axes}
[engine]
loop = "{loop}"
[criteria]
position_tol_m = 1e-3
force_tol_N = 0.1
reach_tol = [1e-2, 1e-2]
divergence_abs = 100.0
"""


GRID = """
[axes."suboptimal.V_M1"]
linspace = [40.0, 120.0, {runs}]
"""
MONTE_CARLO = """
[axes."plant.m1"]
uniform = [1.05, 1.95]
[axes."plant.m2"]
uniform = [0.7, 1.3]
[axes."plant.mu"]
uniform = [0.05, 0.3]
also = ["plant.mu_s"]
[axes."suboptimal.V_M1"]
uniform = [40.0, 120.0]
[axes."suboptimal.V_M2"]
uniform = [10.0, 30.0]
"""


def spec_text(runs: int, duration: float, rate: float, loop: str, study: str) -> str:
    grid = study == "grid"
    return SPEC.format(duration=duration, rate=rate, loop=loop, draws=1 if grid else runs,
                       axes=GRID.format(runs=runs) if grid else MONTE_CARLO)


def worker_memory() -> tuple[int, int]:
    """(RSS now, peak RSS) of this process [bytes] (run in each worker)."""
    import resource

    import psutil
    return psutil.Process().memory_info().rss, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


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


@contextmanager
def around_the_c_loop(out: list[float]) -> Iterator[None]:
    """Appends to ``out`` the thread CPU [s] of the block less that of its compiled-loop calls:
    the Python code around the C loop alone (others' load moves the loop's own time by more
    than that code costs)."""
    original, inner = compiled_loop.CompiledLoop._call, [0.0]

    def timed(self, spec):
        c = time.thread_time()
        try:
            return original(self, spec)
        finally:
            inner[0] += time.thread_time() - c

    compiled_loop.CompiledLoop._call = timed
    c0 = time.thread_time()
    try:
        yield
    finally:
        compiled_loop.CompiledLoop._call = original
        out.append(time.thread_time() - c0 - inner[0])


def bare(spec) -> tuple[float, float, float]:
    """The runs as ``simulate`` does them (loop and metadata) with the spec's loop: (wall,
    CPU, thread CPU around the C loop [s])."""
    scenarios = [(load_scenario(spec.scenario, spec.overrides(r)), spec.controller_of(r))
                 for r in spec.runs()]
    warm_up()
    make_loop(scenarios[0][0], scenarios[0][1], spec.engine["loop"]).run()   # library loaded
    around: list[float] = []
    t0, c0 = time.perf_counter(), cpu_s()
    with around_the_c_loop(around):
        for sc, kind in scenarios:
            loop = make_loop(sc, kind, spec.engine["loop"])
            loop.run()
            loop.metadata()
    return time.perf_counter() - t0, cpu_s() - c0, around[0]


def floor(spec_path: Path, procs: int) -> tuple[float, float, float]:
    """(wall, CPU, mean wall of one run [s]) of ``procs`` plain processes each doing every
    ``procs``-th bare run, started together at a barrier after each one's warm-up."""
    ctx = multiprocessing.get_context("spawn")     # fresh interpreters, as Dask's workers are
    barrier, results = ctx.Barrier(procs + 1), ctx.Queue()
    workers = [ctx.Process(target=_floor_share, args=(str(spec_path), i, procs, barrier, results))
               for i in range(procs)]
    for w in workers:
        w.start()
    barrier.wait()
    t0 = time.perf_counter()
    shares = [results.get() for _ in workers]
    elapsed = time.perf_counter() - t0
    for w in workers:
        w.join()
    runs = [r for _, share in shares for r in share]
    return elapsed, sum(c for c, _ in shares), sum(runs) / len(runs)


def _floor_share(spec_path: str, index: int, procs: int, barrier, results) -> None:
    """One floor process: its share of the bare runs, timed from the barrier; puts (CPU [s],
    wall of each run [s])."""
    spec = load_spec(spec_path)
    share = [(load_scenario(spec.scenario, spec.overrides(r)), spec.controller_of(r))
             for r in list(spec.runs())[index::procs]]
    warm_up()
    make_loop(share[0][0], share[0][1], spec.engine["loop"]).run()   # library loaded
    barrier.wait()
    c0, walls = time.process_time(), []
    for sc, kind in share:
        t0 = time.perf_counter()
        loop = make_loop(sc, kind, spec.engine["loop"])
        loop.run()
        loop.metadata()
        walls.append(time.perf_counter() - t0)
    results.put((time.process_time() - c0, walls))


def serial(spec) -> tuple[float, float, float, float, float]:
    """(wall, CPU, mean wall of one run [s], the runs' own CPU [s], thread CPU around the C
    loop [s]) of the runs through the sweep's run code."""
    payload, tasks = payload_of(spec), tasks_of(spec, set())
    runner.run_batch(payload, tasks[:1], spec.criteria)      # files written, library loaded
    around: list[float] = []
    t0, c0 = time.perf_counter(), cpu_s()
    with around_the_c_loop(around):
        rows = runner.run_batch(payload, tasks, spec.criteria)
    elapsed, cpu = time.perf_counter() - t0, cpu_s() - c0
    assert not [r["error"] for r in rows if r["error"]]
    return (elapsed, cpu, sum(r["wall_s"] for r in rows) / len(rows),
            sum(r["cpu_s"] for r in rows), around[0])


@dataclass
class Parallel:
    """The sweep on the cluster: wall, CPU of all processes, start-up [s], tasks, worker
    memory, the fraction of the sweep's wall time the workers spent in runs (the rows' wall_s;
    the rest is Dask's and the client's), the mean wall time of one run [s], the runs' own CPU
    [s] (the rows' cpu_s) and the tail [s]: the first worker's last task ended this long before
    the last one's (Dask's task stream), and the idle cluster's CPU per second of wall time
(heartbeats, monitors: a cost per second, not per task, which a loaded machine's longer
wall time inflates)."""

    wall: float
    cpu: float
    startup: float
    n_tasks: int
    memory: list
    busy: float
    run_wall: float
    run_cpu: float
    tail: float
    idle_cpu_per_s: float


def parallel(spec, workers: int, out: Path) -> Parallel:
    """The sweep on a new local cluster, the one `smc-hil sweep` starts."""
    from dask.distributed import get_task_stream
    t0 = time.perf_counter()
    with open_client(None, workers) as client:
        client.wait_for_workers(workers)
        client.run(warm_up)
        startup = time.perf_counter() - t0
        idle = idle_cpu_per_s(IDLE_S)
        with get_task_stream(client) as stream:
            t1, c1 = time.perf_counter(), cpu_s()
            summary = run_sweep(spec, out, scheduler=client.scheduler.address, progress=False)
            elapsed, cpu = time.perf_counter() - t1, cpu_s() - c1
        memory = list(client.run(worker_memory).values())
    assert summary.ran == spec.n_runs and summary.failed == 0
    rows = read_results(out)
    run_walls = rows.column("wall_s").to_pylist()
    return Parallel(elapsed, cpu, startup, len(batches(spec, tasks_of(spec, set()), workers)),
                    memory, sum(run_walls) / (workers * elapsed), sum(run_walls) / len(run_walls),
                    sum(rows.column("cpu_s").to_pylist()), tail_s(stream.data, workers), idle)


#: Seconds the cluster is watched idle before the sweep.
IDLE_S = 3.0


def idle_cpu_per_s(seconds: float) -> float:
    """CPU [s] per second of wall time of this process and the cluster's, doing nothing."""
    c0, t0 = cpu_s(), time.perf_counter()
    time.sleep(seconds)
    return (cpu_s() - c0) / (time.perf_counter() - t0)


def tail_s(records: list[dict], workers: int) -> float:
    """Seconds from the first worker's last task's end to the last worker's (task stream); a
    worker that got no task waited all the time from the first task's start."""
    last: dict[str, float] = {}
    for rec in records:
        end = max(ss["stop"] for ss in rec["startstops"])
        last[rec["worker"]] = max(last.get(rec["worker"], 0.0), end)
    if len(last) < workers:
        return max(last.values()) - min(ss["start"] for r in records for ss in r["startstops"])
    return max(last.values()) - min(last.values())


def task_cost(n: int, workers: int, repeat: int) -> int:
    """Dask's fixed cost per task: ``n`` tasks of one 10-step run each on the local cluster,
    ``repeat`` times (medians: a shared machine's load moves a single figure by 50 %); CPU per
    task of the client (with the LocalCluster's scheduler and nannies in it) and of the workers,
    minus the same runs done serially in this thread just before; Dask's own floor, ``n`` no-op
    tasks mapped and gathered alike; the idle cluster's CPU for comparison."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tasks.toml"
        text = spec_text(n, 0.002, 5000.0, "compiled", "grid")
        path.write_text(text.replace("[engine]\n", "[engine]\nruns_per_task = 1\n"))
        spec = load_spec(path)
        payload, tasks = payload_of(spec), tasks_of(spec, set())
        runner.run_batch(payload, tasks[:2], spec.criteria)
        with open_client(None, workers) as client:
            client.wait_for_workers(workers)
            client.run(runner.run_batch, payload, tasks[:2], spec.criteria)
            a, t0 = process_cpu(), time.perf_counter()
            time.sleep(5.0)
            idle = (sum(process_cpu().values()) - sum(a.values())) / (time.perf_counter() - t0)
            reps = [_task_cost_once(client, spec, payload, tasks, Path(tmp) / f"out{i}")
                    for i in range(repeat)]
    print(f"{n} tasks of one 10-step run, {workers} workers, {repeat} times; load average "
          f"{os.getloadavg()[0]:.1f} after; idle cluster {idle * 1e3:.0f} ms CPU per second")
    for r in reps:
        print(f"  wall {r['wall']:.2f} s, load {r['load']:.1f}: per task client and scheduler "
              f"{r['client'] / n * 1e3:.2f} ms, workers {r['workers'] / n * 1e3:.2f} ms, the run "
              f"itself {r['run'] / n * 1e3:.2f} ms -> fixed cost {r['fixed'] / n * 1e3:.2f} ms; "
              f"Dask's floor (no-op tasks) {r['noop'] / n * 1e3:.2f} ms")
    med = {k: statistics.median(r[k] for r in reps) / n for k in ("fixed", "noop", "wall", "fixed_rows")}
    print(f"  medians per task: Dask's fixed cost {med['fixed'] * 1e3:.2f} ms CPU (min "
          f"{min(r['fixed'] for r in reps) / n * 1e3:.2f}, max {max(r['fixed'] for r in reps) / n * 1e3:.2f}); "
          f"Dask's own floor, {n} no-op tasks with the sweep's arguments, mapped and "
          f"gathered as the sweep does, {med['noop'] * 1e3:.2f} ms; the idle cluster's share "
          f"{idle * med['wall'] * 1e3:.2f} ms")
    print(f"  the same less the runs' own CPU on the cluster (the rows' cpu_s: a run in a worker "
          f"also pays for Dask's use of its caches) instead of serially: {med['fixed_rows'] * 1e3:.2f} ms")
    return aims([Aim("Dask's fixed cost per task, CPU of all processes (median)", med["fixed"], "<",
                     0.005, "ms")])


def _task_cost_once(client, spec, payload, tasks, out: Path) -> dict[str, float]:
    """One round of :func:`task_cost`: the runs serially in this thread, then on the cluster,
    then as many no-op tasks (CPU [s] of each, wall [s] of the sweep, the load average)."""
    c0 = time.thread_time()
    runner.run_batch(payload, tasks, spec.criteria)
    run = time.thread_time() - c0
    a, t0 = process_cpu(), time.perf_counter()
    run_sweep(spec, out, scheduler=client.scheduler.address, progress=False)
    wall, b = time.perf_counter() - t0, process_cpu()
    used = {k: b[k] - a.get(k, 0.0) for k in b}
    noop = noop_cost(client, payload, tasks, spec.criteria,
                     spec.engine.get("collect_interval_s", 0.0))[0]
    on_cluster = sum(read_results(out).column("cpu_s").to_pylist())   # the rows' own
    return {"client": used["client"], "workers": used["workers"], "run": run, "wall": wall,
            "fixed": sum(used.values()) - run, "noop": noop, "load": os.getloadavg()[0],
            "fixed_rows": sum(used.values()) - on_cluster}


def collect_ab(n: int, workers: int, repeat: int) -> int:
    """The client's gather interval alone: ``n`` one-run tasks swept on one cluster with
    ``collect_interval_s`` 0 (a gather per look, the code before it) and engine.toml's value,
    alternated ``repeat`` times (the pair's order swapped each round, so that a change in
    others' load hits both alike); CPU of all processes per task, the runs included."""
    interval = load_toml(ENGINE_DEFAULTS)["engine"]["collect_interval_s"]
    with tempfile.TemporaryDirectory() as tmp:
        specs = {}
        for iv in (0.0, interval):
            path = Path(tmp) / f"collect{iv}.toml"
            path.write_text(spec_text(n, 0.002, 5000.0, "compiled", "grid").replace(
                "[engine]\n", f"[engine]\nruns_per_task = 1\ncollect_interval_s = {iv}\n"))
            specs[iv] = load_spec(path)
        cpu: dict[float, list[float]] = {iv: [] for iv in specs}
        with open_client(None, workers) as client:
            client.wait_for_workers(workers)
            first = specs[0.0]
            client.run(runner.run_batch, payload_of(first), tasks_of(first, set())[:2], first.criteria)
            for r in range(repeat):
                for iv in sorted(specs, reverse=bool(r % 2)):
                    c0 = cpu_s()
                    run_sweep(specs[iv], Path(tmp) / f"out{iv}-{r}", scheduler=client.scheduler.address,
                              progress=False)
                    cpu[iv].append((cpu_s() - c0) / n)
    print(f"{n} one-run tasks, {workers} workers, {repeat} rounds; load average {os.getloadavg()[0]:.1f} after")
    for iv, values in cpu.items():
        print(f"  collect_interval_s = {iv:g}: CPU of all processes per task {statistics.median(values) * 1e3:.2f} "
              f"ms (median; rounds {', '.join(f'{v * 1e3:.2f}' for v in values)})")
    lower = sum(a < b for a, b in zip(cpu[interval], cpu[0.0]))
    print(f"  lower with {interval:g} s in {lower} of {repeat} rounds")
    return 0


def _noop(*_args) -> None:
    return None


def noop_cost(client, payload, tasks: list, criteria: dict,
              collect_interval_s: float = 0.0) -> tuple[float, float]:
    """(CPU of all processes [s], wall [s]) of ``n`` tasks that do nothing, submitted in one
    map and gathered as they complete, at most every ``collect_interval_s`` while more tasks
    are left than workers (the sweep's ``[engine]`` of the tree measured; 0: at once), with
    the arguments the sweep's tasks have (the payload's digest, a batch of one run, the
    criteria): Dask's floor per task, what no change in the sweep's code can go below."""
    from dask.distributed import as_completed
    n, workers = len(tasks), len(client.scheduler_info()["workers"])
    a, t0 = process_cpu(), time.perf_counter()
    futures = client.map(_noop, [payload.digest()] * n, [[t] for t in tasks], [criteria] * n,
                         pure=False)
    queue = as_completed(futures)
    for done in queue.batches():
        client.gather(done)
        if collect_interval_s > 0 and queue.count() > workers:
            time.sleep(collect_interval_s)
    b = process_cpu()
    return sum(b.values()) - sum(a.values()), time.perf_counter() - t0


def process_cpu() -> dict[str, float]:
    """CPU [s] of this process (client, LocalCluster scheduler, nannies) and of its children."""
    import psutil
    me = psutil.Process()
    out = {"client": sum(me.cpu_times()[:2]), "workers": 0.0}
    for child in me.children(recursive=True):
        try:
            out["workers"] += sum(child.cpu_times()[:2])
        except psutil.NoSuchProcess:
            pass
    return out


def report_cluster(n: int, w: int, par: Parallel) -> None:
    mib = 1024 * 1024
    print(f"  sweep on the cluster    {par.wall:8.2f} s   {w * par.wall / n * 1e3:7.1f} ms/run/worker"
          f"   {n / par.wall / w:6.1f} runs/s/worker   (cluster start-up {par.startup:.1f} s, not "
          f"counted; {par.n_tasks} tasks)")
    print("  worker memory after the sweep: " + ", ".join(
        f"RSS {now / mib:.0f} MiB (peak {peak / mib:.0f} MiB)" for now, peak in par.memory))


def report_where(par: Parallel, run_serial: float, c_runs_serial: float) -> None:
    """Where the cluster's wall and CPU time went."""
    print(f"  workers busy with runs  {par.busy:8.1%} of the sweep's wall time (the rest: Dask and "
          f"the client); the tail {par.tail * 1e3:.0f} ms (first worker done to last); one run "
          f"{par.run_wall * 1e3:.1f} ms on the cluster against {run_serial * 1e3:.1f} ms serially "
          f"({par.run_wall / run_serial:.2f}x: the cores)")
    dask_cpu = par.cpu - par.run_cpu
    background = par.idle_cpu_per_s * par.wall
    print(f"  the runs' own CPU (rows' cpu_s) {par.run_cpu:.2f} s on the cluster against "
          f"{c_runs_serial:.2f} s serially ({par.run_cpu / c_runs_serial:.3f}x); the rest of the "
          f"cluster's CPU {dask_cpu:.2f} s = {dask_cpu / par.n_tasks * 1e3:.1f} ms per task "
          f"(Dask, client, Parquet; aim < 5 ms)")
    print(f"    of which the idle cluster's background {par.idle_cpu_per_s * 1e3:.1f} ms CPU per "
          f"second x {par.wall:.1f} s = {background:.2f} s; without it "
          f"{(dask_cpu - background) / par.n_tasks * 1e3:.1f} ms per task")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--rate", type=float, default=5000.0, help="control rate [Hz]")
    ap.add_argument("--loop", choices=("compiled", "python"), default="compiled")
    ap.add_argument("--study", choices=("grid", "monte-carlo"), default="grid")
    ap.add_argument("--cluster-only", action="store_true", help="skip bare, floor and serial")
    ap.add_argument("--task-cost", type=int, metavar="N",
                    help="only Dask's fixed cost per task, over N one-run tasks")
    ap.add_argument("--tree", type=Path, metavar="DIR", help="measure the code of this source tree")
    ap.add_argument("--repeat", type=int, default=5, metavar="R",
                    help="--task-cost: rounds on one cluster (medians printed; default 5)")
    ap.add_argument("--collect-ab", action="store_true",
                    help="with --task-cost N: collect_interval_s 0 against engine.toml's, alternated R times")
    args = ap.parse_args()
    print(f"code measured: {Path(runner.__file__).resolve().parents[2]}")
    if args.task_cost and args.collect_ab:
        return collect_ab(args.task_cost, args.workers, args.repeat)
    if args.task_cost:
        return task_cost(args.task_cost, args.workers, args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.toml"
        path.write_text(spec_text(args.runs, args.duration, args.rate, args.loop, args.study))
        spec = load_spec(path)
        load0 = os.getloadavg()[0]
        if not args.cluster_only:
            t_bare, c_bare, around_bare = bare(spec)
            t_floor, c_floor, run_floor = floor(path, args.workers)
            t_serial, c_serial, run_serial, c_runs_serial, around_serial = serial(spec)
        par = parallel(spec, args.workers, Path(tmp) / "out")
        load1 = os.getloadavg()[0]
    n, w = spec.n_runs, args.workers
    print(f"{n} runs ({args.study}) of {args.duration} s at {args.rate:g} Hz, {args.loop} loop, "
          f"{w} workers, {par.n_tasks} tasks; load average {load0:.1f} before, {load1:.1f} after, "
          f"{os.cpu_count()} cores")
    if args.cluster_only:
        report_cluster(n, w, par)
        print(f"  workers busy with runs {par.busy:.1%} of the wall time; one run "
              f"{par.run_wall * 1e3:.1f} ms; the tail {par.tail * 1e3:.0f} ms")
        # others' load stretches the wall time; the CPU time barely moves with it
        print(f"  wall {par.wall:.1f} s = {par.wall / 60:.2f} min; CPU of all processes {par.cpu:.1f} s "
              f"= {par.cpu / n * 1e3:.1f} ms per run; {w} free cores would take "
              f"{par.cpu / w:.1f} s = {par.cpu / w / 60:.2f} min (CPU / workers, a projection)")
        return 0
    t_par = par.wall
    eff, eff_floor = t_serial / (w * t_par), t_bare / (w * t_floor)
    print(f"  bare simulate, serial   {t_bare:8.2f} s   {t_bare / n * 1e3:7.1f} ms/run")
    print(f"  two bare processes      {t_floor:8.2f} s   {w * t_floor / n * 1e3:7.1f} ms/run/worker"
          f"   ({w} plain processes, no Dask, each every {w}th run at once: one run "
          f"{run_floor * 1e3:.1f} ms against {t_bare / n * 1e3:.1f} serially, "
          f"{run_floor / (t_bare / n):.2f}x)")
    print(f"  sweep code, serial      {t_serial:8.2f} s   {t_serial / n * 1e3:7.1f} ms/run")
    report_cluster(n, w, par)
    print(f"floor: efficiency of the plain processes {eff_floor:8.1%}   (the machine's own: "
          f"bare serial / ({w} x two bare processes))")
    print(f"parallel efficiency       {eff:8.1%}   (aim >= 90 %); against the floor "
          f"{eff / eff_floor:.1%}")
    print(f"overhead vs bare simulate {w * t_par / t_bare - 1:8.1%}   (aim < 5 %; sweep code "
          f"alone {t_serial / t_bare - 1:.1%}); the cluster against the plain processes "
          f"{t_par / t_floor - 1:+.1%} (wall)")
    print(f"Dask cost per task        {(w * t_par - t_serial) / par.n_tasks * 1e3:8.1f} ms (wall x "
          f"workers); against the floor {(t_par - t_floor) * w / par.n_tasks * 1e3:.1f} ms")
    report_where(par, run_serial, c_runs_serial)
    print(f"CPU time: bare {c_bare:.2f} s, plain processes {c_floor:.2f} s, sweep code {c_serial:.2f} s,"
          f" cluster sweep {par.cpu:.2f} s (all processes); load average {load0:.1f} before, "
          f"{load1:.1f} after, {os.cpu_count()} cores")
    print(f"  CPU overhead vs bare simulate {par.cpu / c_bare - 1:8.1%}   (sweep code alone "
          f"{c_serial / c_bare - 1:.1%}; plain processes {c_floor / c_bare - 1:.1%})")
    print(f"  CPU efficiency (run work / cluster CPU) {c_serial / par.cpu:8.1%}   Dask CPU per task "
          f"{(par.cpu - c_serial) / par.n_tasks * 1e3:.1f} ms (of which the runs' own, slower on "
          f"shared cores: {(par.run_cpu - c_runs_serial) / par.n_tasks * 1e3:.1f} ms)")
    own = (around_serial - around_bare) / n
    print(f"the Python code around the C loop, thread CPU per run: bare simulate "
          f"{around_bare / n * 1e3:.3f} ms, the sweep's run code {around_serial / n * 1e3:.3f} ms: the "
          f"sweep's own {own * 1e3:.3f} ms per run (bare looks its loop library up each run)")
    floor_over = w * t_floor / t_bare - 1
    return aims([
        Aim("the sweep's own run code per run (thread CPU around the C loop)", own, "<", 0.001,
            "ms"),
        Aim("parallel efficiency (serial sweep code / workers x cluster)", eff, ">=", 0.90),
        Aim("overhead, wall, against bare simulate serially", w * t_par / t_bare - 1, "<", 0.05,
            note=f"the machine's floor alone, two plain processes: {floor_over:+.1%}"),
        Aim("overhead, wall, against the two plain processes", t_par / t_floor - 1, "<", 0.05,
            note="what Dask and the sweep's code add to the machine's floor"),
        Aim("overhead, CPU of all processes, against bare simulate", par.cpu / c_bare - 1, "<",
            0.05, note=f"the plain processes' own: {c_floor / c_bare - 1:+.1%}"),
    ])


@dataclass(frozen=True)
class Aim:
    """One aim of issue 19: ``what``, the ``measured`` figure, ``op`` (">=" or "<"), the
    ``limit``, in ``unit`` ("%": a fraction; "ms": seconds), and a note."""

    what: str
    measured: float
    op: str
    limit: float
    unit: str = "%"
    note: str = ""

    def met(self) -> bool:
        return self.measured >= self.limit if self.op == ">=" else self.measured < self.limit

    def show(self, x: float) -> str:
        return f"{x * 100:+.1f} %" if self.unit == "%" else f"{x * 1e3:.2f} ms"


def aims(rows: list[Aim]) -> int:
    """Print each aim as met or MISSED; 1 if any was missed (the benchmark's exit status)."""
    print("aims (issue 19), each against the figures above:")
    for a in rows:
        print(f"  {a.what:<54} {a.show(a.measured):>9}  aim {a.op} {a.show(a.limit).lstrip('+')}: "
              f"{'met' if a.met() else 'MISSED'}" + (f"  ({a.note})" if a.note else ""))
    return 0 if all(a.met() for a in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
