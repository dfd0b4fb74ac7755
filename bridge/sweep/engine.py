"""The sweep on Dask distributed: a LocalCluster by default, any running cluster by address.

Layout of ``--out DIR``::

    DIR/sweep.json               the spec's identity (digest), axes, run count
    DIR/spec.toml                a copy of the spec
    DIR/results/part-A-B.parquet rows (run_ids A..B), one file per rows_per_part rows or
                                 part_interval_s seconds of completed tasks
    DIR/figures/*.png            the default maps (bridge/sweep/plots.py)

Rows are written on the client as tasks complete, in batches (to a temporary name, then renamed), so
an interrupted sweep leaves only whole files: a valid partial dataset (:func:`read_results`
reads it; at the end the parts get one schema, so any Parquet reader reads DIR/results/). ``--resume`` reads the
run_ids present and submits only the missing ones. A worker killed mid-task makes Dask retry
the task on another worker (its result arrives once, so no duplicated rows); a batch that kills
its workers every time is split into single runs, and a run that still kills its worker
becomes an error row.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

from bridge.config.scenario import load_scenario
from bridge.plant.plant_map import fmu_files
from bridge.sweep.plugin import PayloadPlugin
from bridge.sweep.runner import Payload, Task, identity, run_installed, unpack_rows
from bridge.sweep.spec import ENGINE_DEFAULTS, Spec
from fmu_src.build import ensure_loop_library
from smc_hil.config import load_toml
from smc_hil.errors import UserError
from smc_hil.paths import prepare_out_dir

RESULTS = "results"
META = "sweep.json"
#: Seconds to wait for a running scheduler at --scheduler before giving up.
CONNECT_TIMEOUT_S = 10.0
#: The local scheduler without a dashboard; its HTTP server (health checks) still starts, on a
#: free loopback port: the default 8787 may be taken (another sweep, another cluster), and
#: Dask would then print a warning into the sweep's one progress line.
NO_DASHBOARD = {"dashboard": False, "dashboard_address": "127.0.0.1:0"}
#: The dask.config key of the processes' event loop ([dask] in engine.toml).
EVENT_LOOP = "distributed.admin.event-loop"


@dataclass
class Summary:
    """What a sweep did: runs in the spec, already present, run now, failed (error rows)."""

    total: int
    present: int
    ran: int = 0
    failed: int = 0
    wall_s: float = 0.0


# ---------------------------------------------------------------------------------------------
# Results on disk


def part_files(out: Path) -> list[Path]:
    return sorted((out / RESULTS).glob("part-*.parquet"))


def read_results(out: str | Path):
    """All rows written so far as one pyarrow Table (column types unified over the parts)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    tables = [pq.read_table(p) for p in part_files(Path(out))]
    if not tables:
        return pa.table({"run_id": pa.array([], pa.int64())})
    return pa.concat_tables(tables, promote_options="permissive")


def unify_parts(out: Path) -> int:
    """Rewrite the parts whose schema differs from the union of all parts (a column a task
    never filled, one all None), so that any Parquet reader (pandas, polars, DuckDB, Spark)
    reads DIR/results/ as one dataset; returns how many were rewritten."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    paths = part_files(out)
    schemas = [pq.read_schema(p) for p in paths]
    if not schemas:
        return 0
    union = pa.unify_schemas(schemas, promote_options="permissive")
    rewritten = 0
    for path, schema in zip(paths, schemas):
        if schema.equals(union):
            continue
        table = pq.read_table(path)
        columns = [table.column(f.name).cast(f.type) if f.name in table.column_names
                   else pa.nulls(table.num_rows, f.type) for f in union]
        tmp = path.with_suffix(".tmp")
        pq.write_table(pa.table(columns, schema=union), tmp)
        os.replace(tmp, path)
        rewritten += 1
    return rewritten


def done_run_ids(out: Path) -> set[int]:
    import pyarrow.parquet as pq
    ids: set[int] = set()
    for p in part_files(out):
        ids.update(pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist())
    return ids


def write_part(out: Path, rows: list[dict]) -> Path:
    """Rows as ``results/part-FIRST-LAST.parquet`` (their smallest and largest run_id; the
    parts' run_ids are disjoint, so the names are unique), atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    columns = list(dict.fromkeys(c for r in rows for c in r))
    table = pa.table({c: pa.array([r.get(c) for r in rows]) for c in columns})
    ids = sorted(r["run_id"] for r in rows)
    path = out / RESULTS / f"part-{ids[0]:09d}-{ids[-1]:09d}.parquet"
    tmp = path.with_suffix(".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


class PartWriter:
    """Rows collected on the client and written as one part per ``rows_per_part`` rows or
    ``interval_s`` seconds, whichever comes first: a part per task would cost a Parquet file
    (about 5-10 ms of client CPU, on the cores the workers use) for every task. The first
    task's rows are written at once, so the first results are on disk as early as before."""

    def __init__(self, out: Path, rows_per_part: int, interval_s: float) -> None:
        self.out, self.rows_per_part, self.interval_s = out, rows_per_part, interval_s
        self.rows: list[dict] = []
        self.last = time.monotonic()
        self.written = 0

    def add(self, rows: list[dict]) -> None:
        self.rows.extend(rows)
        if (not self.written or len(self.rows) >= self.rows_per_part
                or time.monotonic() - self.last >= self.interval_s):
            self.flush()

    def flush(self) -> None:
        if self.rows:
            write_part(self.out, self.rows)
            self.written += 1
        self.rows, self.last = [], time.monotonic()


def _prepare(spec: Spec, out: Path, resume: bool) -> set[int]:
    """Check DIR against the spec; write sweep.json and spec.toml; return run_ids present."""
    meta_path = out / META
    if meta_path.is_file():
        meta = json.loads(meta_path.read_text())
        if not resume:
            raise UserError(f"--out: {out} already holds a sweep ({meta['spec']}); add --resume "
                            "to continue it or choose a new folder")
        if meta["digest"] != spec.digest:
            raise UserError(f"--resume: {out} holds a sweep of another spec (digest "
                            f"{meta['digest']}, {spec.source} is {spec.digest}); use a new --out")
    prepare_out_dir(out)
    (out / RESULTS).mkdir(exist_ok=True)
    meta = {"spec": spec.source, "digest": spec.digest, "scenario": spec.scenario,
            "family": spec.family, "n_runs": spec.n_runs, "draws": spec.draws,
            "axes": [{"key": a.key, "kind": a.kind, "log": a.log, "n": len(a.values)}
                     for a in spec.axes]}
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    shutil.copyfile(spec.source, out / "spec.toml")
    return done_run_ids(out)


# ---------------------------------------------------------------------------------------------
# Tasks


def tasks_of(spec: Spec, skip: set[int]) -> list[Task]:
    """The runs still to do, as worker tasks."""
    return [Task(r, spec.controller_of(r), tuple(spec.overrides(r)), spec.faults_of(r))
            for r in spec.runs() if r.run_id not in skip]


def payload_of(spec: Spec) -> Payload:
    """Base scenario text and every FMU the runs need (each FMI version an axis may pick)."""
    base = load_scenario(spec.scenario)
    versions = {base.run["fmi_version"], spec.fixed.get("scenario.fmi_version", base.run["fmi_version"])}
    for axis in spec.axes:
        if axis.key == "scenario.fmi_version":
            versions = set(axis.values)
    fmus = {key: path.read_bytes() for key, path in fmu_files(base, versions).items()}
    path = Path(base.source)
    loop, libraries = spec.engine["loop"], {}
    if loop == "compiled" and base.plant_fmu is None:   # a [plant_fmu] runs the Python loop
        libraries[base.model] = ensure_loop_library(base.model).read_bytes()
    return Payload(path.stem, path.read_text(), fmus, loop, libraries)


def run_steps(spec: Spec, task: Task, base_run: dict) -> float:
    """Control steps of a run (duration x rate), from its values without loading it."""
    def value(key: str) -> float:
        name = f"scenario.{key}"
        return float(task.run.values.get(name, spec.fixed.get(name, base_run[key])))
    return value("duration_s") * value("rate_hz")


def _step_cost(eng: dict, task: Task) -> float:
    """Seconds per control step of the task's loop (a [faults] run takes the Python loop)."""
    compiled = eng["loop"] == "compiled" and task.faults is None
    return eng["compiled_step_cost_s"] if compiled else eng["step_cost_s"]


def batches(spec: Spec, tasks: list[Task], workers: int) -> list[list[Task]]:
    """Consecutive runs grouped by guided self-scheduling: each task takes ``1 / (guided_split
    x workers)`` of the estimated run time not yet grouped, clamped to [``task_overhead_s`` /
    ``max_overhead``, ``max_task_s``]. Dask starts the tasks in this order on whichever worker
    is free, so the first, large tasks keep the count of tasks (and their fixed cost) low and
    the last, small ones bound the tail, in which one worker still runs while the others wait,
    to about the smallest task -- also where the cost estimate is off or one worker is slowed.
    (Equal tasks left a whole task's tail: 19 tasks on 2 workers, one idle for the last.)"""
    eng = spec.engine
    if "runs_per_task" in eng:
        n = eng["runs_per_task"]
        return [tasks[i:i + n] for i in range(0, len(tasks), n)]
    base = load_scenario(spec.scenario).run
    cost = [run_steps(spec, t, base) * _step_cost(eng, t) for t in tasks]
    return [tasks[a:b] for a, b in guided_bounds(cost, workers, eng["guided_split"],
                                                 eng["task_overhead_s"] / eng["max_overhead"],
                                                 eng["max_task_s"])]


def guided_bounds(cost: list[float], workers: int, split: int, min_s: float,
                  max_s: float) -> list[tuple[int, int]]:
    """(start, stop) of each batch of runs of estimated ``cost`` [s]: a batch is closed once it
    holds ``remaining / (split x workers)`` clamped to [min_s, max_s], remaining being the cost
    not yet grouped when the batch opened."""
    remaining = sum(cost)
    out, start, acc = [], 0, 0.0
    target = _guided_target(remaining, workers, split, min_s, max_s)
    for i, c in enumerate(cost):
        acc += c
        if acc >= target * (1 - 1e-9):      # 50 x 0.05 s is 2.4999... s: a whole 2.5 s task
            out.append((start, i + 1))
            remaining -= acc
            start, acc = i + 1, 0.0
            target = _guided_target(remaining, workers, split, min_s, max_s)
    return out + ([(start, len(cost))] if start < len(cost) else [])


def _guided_target(remaining: float, workers: int, split: int, min_s: float, max_s: float) -> float:
    return min(max(remaining / (split * max(workers, 1)), min_s), max_s)


# ---------------------------------------------------------------------------------------------
# The cluster


@contextmanager
def local_cluster(workers: int | None = None) -> Iterator:
    """A LocalCluster on 127.0.0.1 only: ``workers`` worker processes (default: as many as
    cores) with one thread each, the [dask] settings of engine.toml, no dashboard."""
    import dask
    from dask.distributed import LocalCluster
    n = workers or os.cpu_count() or 1
    with dask.config.set(local_dask_config()):
        with _sigint_blocked():  # the worker processes are spawned in here
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None,
                                   scheduler_kwargs=NO_DASHBOARD, silence_logs=logging.ERROR)
        with cluster:
            yield cluster


@contextmanager
def _sigint_blocked() -> Iterator[None]:
    """SIGINT ignored -- and blocked, so that none is lost -- while the worker processes are
    spawned: they inherit SIG_IGN through exec (and then neither Python nor asyncio installs a
    KeyboardInterrupt handler), so Ctrl-C in a terminal, sent to the whole process group,
    reaches the sweep alone, which says so in one line and stops the cluster, instead of every
    worker printing its traceback. A Ctrl-C during the spawning stays pending (a blocked signal
    is kept even while ignored) and reaches the sweep's own handler when this ends. (A worker
    respawned after a crash is spawned with the normal disposition.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)  # first the handler, then the pending signal
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


class _CtrlC:
    """Remembers a Ctrl-C while the sweep runs. Python raises KeyboardInterrupt wherever the
    main thread is, and inside a callback the interpreter calls for itself -- distributed's
    GC diagnosis is a gc callback -- it is printed as "Exception ignored" and lost: the sweep
    ran on to its end and exited 0. The flag keeps it; the sweep looks after each batch of
    results (:meth:`check`)."""

    def __init__(self) -> None:
        self.pressed, self._old = False, None

    def __enter__(self) -> _CtrlC:
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def _on_sigint(self, _signum, _frame) -> None:
        self.pressed = True
        raise KeyboardInterrupt

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C was pressed (also when its first one was lost)."""
        if self.pressed:
            raise KeyboardInterrupt

    def __exit__(self, *_exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


@contextmanager
def open_client(scheduler: str | None, workers: int | None) -> Iterator:
    """A Dask client: of a new :func:`local_cluster`, or of the running scheduler at
    ``scheduler``."""
    from dask.distributed import Client
    if scheduler is None:
        with local_cluster(workers) as cluster, Client(cluster, direct_to_workers=True) as client:
            try:
                yield client
            finally:
                _quiet_before_closing(client)
        return
    if workers is not None:
        raise UserError("--workers: applies to the local cluster only; a running cluster at "
                        "--scheduler has its own workers")
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S,
                        direct_to_workers=_on_loopback(scheduler))
    except (OSError, TimeoutError, ValueError) as exc:
        raise UserError(f"--scheduler: cannot connect to {scheduler}: {exc}") from None
    try:
        _check_threads(client, scheduler)
        yield client
    finally:
        client.close()


def _quiet_before_closing(client) -> None:
    """Only critical Dask log lines from the local workers from here on: while the cluster
    closes, a worker's heartbeat can meet the closed scheduler and log an error with its
    traceback (seen at load 10), under the sweep's one progress line. The runs are over then;
    a failed run is a row, a lost worker an error row, neither a log line."""
    with suppress(Exception):       # a cluster that cannot be reached any more: nothing to quiet
        client.run(_only_critical_logs)


def _only_critical_logs() -> None:
    logging.getLogger("distributed").setLevel(logging.CRITICAL)


def _on_loopback(address: str) -> bool:
    """Whether the scheduler listens on this machine's loopback, so that its workers do too
    and the client can fetch results from them directly: through the scheduler each result is
    relayed once more. A remote cluster's workers may be out of the client's reach (Dask's own
    default), so there results go through the scheduler."""
    from urllib.parse import urlsplit
    host = urlsplit(address if "://" in address else f"tcp://{address}").hostname or ""
    return host == "localhost" or host.startswith("127.") or host == "::1"


def local_dask_config() -> dict:
    """The [dask] table of hil_configs/sweeps/engine.toml (dask.config keys -> values); its
    uvloop event loop only where uvloop is installed (not on Windows: asyncio's own then)."""
    table = load_toml(ENGINE_DEFAULTS).get("dask", {})
    for key, value in table.items():
        if not key.startswith("distributed.") or isinstance(value, (dict, list)):
            raise UserError(f"{ENGINE_DEFAULTS}: dask.{key}: expected a distributed.* key with "
                            "a plain value")
    if table.get(EVENT_LOOP) == "uvloop" and importlib.util.find_spec("uvloop") is None:
        del table[EVENT_LOOP]
    return table


def _check_threads(client, scheduler: str) -> None:
    workers = client.scheduler_info().get("workers", {})
    if not workers:
        raise UserError(f"--scheduler: {scheduler} has no workers (start some: dask worker "
                        f"{scheduler} --nthreads 1)")
    many = [(addr, w["nthreads"]) for addr, w in workers.items() if w["nthreads"] != 1]
    if many:
        raise UserError(f"--scheduler: worker {many[0][0]} has {many[0][1]} threads; FMPy's "
                        "loader changes the working directory, start workers with --nthreads 1")


def worker_count(client) -> int:
    return sum(w["nthreads"] for w in client.scheduler_info().get("workers", {}).values())


# ---------------------------------------------------------------------------------------------
# The sweep


def run_sweep(spec: Spec, out: str | Path, scheduler: str | None = None,
              workers: int | None = None, resume: bool = False, progress: bool = True,
              on_batch: Callable[[object, int], None] | None = None) -> Summary:
    """Run every missing run of ``spec`` and write its rows under ``out``.

    ``on_batch(client, rows_received)`` is called after each completed task (tests use it to
    kill a worker mid-sweep or to interrupt; the rows received are written by the end, also
    of an interrupted sweep).
    """
    out = Path(out)
    present = _prepare(spec, out, resume)
    summary = Summary(spec.n_runs, len(present))
    todo = tasks_of(spec, present)
    if not todo:
        return summary
    payload = payload_of(spec)
    start = time.perf_counter()
    with open_client(scheduler, workers) as client, _bar(len(todo), progress) as bar, \
            _CtrlC() as ctrl_c:
        try:
            _drive(client, spec, payload, todo, out, summary, bar, on_batch, ctrl_c)
        except KeyboardInterrupt:
            print(f"smc-hil: sweep interrupted: {summary.present + summary.ran} of "
                  f"{summary.total} runs are in {out}; --resume continues", file=sys.stderr)
            raise
        finally:
            summary.wall_s = time.perf_counter() - start
            unify_parts(out)
    return summary


def _drive(client, spec: Spec, payload: Payload, todo: list[Task], out: Path, summary: Summary,
           bar, on_batch, ctrl_c: _CtrlC) -> None:
    with _installed(client, payload) as digest:
        criteria = spec.criteria

        def submit(batch: list[Task]):
            return client.submit(run_installed, digest, batch, criteria, pure=False, retries=0)

        # one graph for every batch: a submit per task would cost the client about 1 ms each
        todo_batches = batches(spec, todo, worker_count(client))
        futures = client.map(run_installed, [digest] * len(todo_batches), todo_batches,
                             [criteria] * len(todo_batches), pure=False, retries=0)
        pending = dict(zip(futures, todo_batches))
        parts = PartWriter(out, spec.engine["rows_per_part"], spec.engine["part_interval_s"])
        pause = _Pause(spec.engine["collect_interval_s"], worker_count(client))
        try:
            _collect(pending, submit, payload, parts, summary, bar, client, on_batch, ctrl_c, pause)
        finally:
            parts.flush()        # also when interrupted: every row received is on disk


@contextmanager
def _installed(client, payload: Payload) -> Iterator[str]:
    """The payload installed on every worker of ``client``'s cluster, and on every worker that
    joins while the sweep runs (``bridge.sweep.plugin``); yields its digest, which the tasks
    name it by; uninstalled at the end (the scheduler keeps a plugin until then)."""
    plugin = PayloadPlugin(payload)
    client.register_plugin(plugin)
    try:
        yield payload.digest()
    finally:
        with suppress(Exception):   # a cluster lost or closing: nothing left to uninstall
            client.unregister_worker_plugin(plugin.name)


@dataclass(frozen=True)
class _Pause:
    """How long the client lets results pile up between two gathers: ``interval_s`` [s] while
    more tasks are left than ``workers``, else none. Each look costs a gather (a request, the
    rows and an acknowledgement per worker that holds some); tasks that finish within one
    interval share it, and the workers run on meanwhile (the scheduler hands out the next task, not the
    client). With more tasks left than workers at least one has not started, so a sized
    sweep's last task (no shorter than task_overhead_s / max_overhead, 0.1 s) ends after the
    pause: its end is not delayed."""

    interval_s: float
    workers: int

    def __call__(self, queue) -> None:
        if self.interval_s > 0 and queue.count() > self.workers:
            time.sleep(self.interval_s)


def _collect(pending: dict, submit, payload: Payload, parts: PartWriter, summary: Summary,
             bar, client, on_batch, ctrl_c: _CtrlC, pause: _Pause) -> None:
    """Rows of the tasks as they complete: the tasks finished since the last look are gathered
    in one request (a request per task would cost a round trip each), and the client looks
    at most every ``pause.interval_s`` while tasks are queued (:class:`_Pause`)."""
    from dask.distributed import as_completed
    queue = as_completed(list(pending))
    for done in queue.batches():
        _take(done, pending, submit, queue, payload, parts, summary, bar, client, on_batch)
        ctrl_c.check()
        pause(queue)
    ctrl_c.check()


def _take(done: list, pending: dict, submit, queue, payload: Payload, parts: PartWriter,
          summary: Summary, bar, client, on_batch) -> None:
    """The rows of a batch of completed tasks, gathered in one request."""
    finished = [f for f in done if f.status == "finished"]
    results = dict(zip(finished, client.gather(finished))) if finished else {}
    for future in done:
        rows = _rows_of(future, results, pending.pop(future), pending, submit, queue, payload)
        if rows is None:
            continue
        parts.add(rows)
        summary.ran += len(rows)
        summary.failed += sum(r["error"] is not None for r in rows)
        bar.update(len(rows))
        if on_batch is not None:
            on_batch(client, summary.ran)


def _rows_of(future, results: dict, batch: list[Task], pending: dict, submit, queue,
             payload: Payload) -> list[dict] | None:
    """The rows of a completed task; None if its runs were submitted again one by one."""
    from distributed.scheduler import KilledWorker
    if future in results:
        return unpack_rows(results[future])
    try:
        return unpack_rows(future.result())      # raises the task's error
    except KilledWorker as exc:
        if len(batch) > 1:       # find the run that kills its worker: one task per run
            for task in batch:
                f = submit([task])
                pending[f] = [task]
                queue.add(f)
            return None
        return [_error_row(payload, batch[0], f"worker died running it: {exc}")]


def _error_row(payload: Payload, task: Task, error: str) -> dict:
    row = identity(task, payload.scenario_name)
    row.update({"error": error, "wall_s": None, "cpu_s": None, "worker": None})
    return row


def _bar(total: int, enabled: bool):
    """Runs done, runs/s and ETA on stderr (a disabled bar's update does nothing)."""
    from tqdm import tqdm
    return tqdm(total=total, unit="runs", file=sys.stderr, smoothing=0.1, dynamic_ncols=True,
                disable=not enabled)
