"""A sweep against a multi-process Dask cluster started from the command line, as a cluster of
several machines is reached (README, "Sweeps on a cluster"): ``dask scheduler`` and two
``dask worker`` processes on 127.0.0.1, the sweep given the scheduler's address -- its rows
equal those of the LocalCluster run, row by row."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sweep_specs import CRITERIA

from bridge.sweep.engine import read_results, run_sweep
from bridge.sweep.spec import load_spec

DASK = [str(Path(sys.executable).with_name("dask")), "scheduler"]   # the CLI of the README
WORKER = [str(Path(sys.executable).with_name("dask")), "worker"]
#: Seconds for the scheduler to write its file and for the workers to join (a loaded machine).
START_TIMEOUT_S = 120.0
#: Columns that say where and how fast a run ran, not what it computed.
WHERE = ("wall_s", "cpu_s", "wall_time_s", "worker")
SPEC = """
[sweep]
scenario = "cartesian"
seed = 11
draws = 3
[fixed.scenario]
duration_s = 0.4
rate_hz = 2000.0
[axes."plant.m1"]
uniform = [1.2, 1.8]
[axes."suboptimal.V_M1"]
values = [50.0, 80.0]
[engine]
runs_per_task = 2
""" + CRITERIA


def _wait_for(predicate, what: str) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} within {START_TIMEOUT_S} s")
        time.sleep(0.2)


@pytest.fixture()
def cli_cluster(tmp_path):
    """``dask scheduler --host 127.0.0.1`` and two ``dask worker --nthreads 1`` processes (no
    dashboards), stopped and waited for at the end; yields the scheduler's address."""
    file = tmp_path / "scheduler.json"
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}
    procs = [subprocess.Popen([*DASK, "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(file)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait_for(lambda: file.is_file() and file.stat().st_size > 0, "the scheduler's file")
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for i in range(2):
            procs.append(subprocess.Popen(
                [*WORKER, address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--name", f"cli-{i}"], env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from dask.distributed import Client  # deferred: dask.distributed only where a cluster runs
        with Client(address, timeout=START_TIMEOUT_S) as client:
            client.wait_for_workers(2, timeout=START_TIMEOUT_S)
            hosts = [w["host"] for w in client.scheduler_info()["workers"].values()]
        assert hosts == ["127.0.0.1", "127.0.0.1"]
        yield address
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in reversed(procs):
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _rows(out: Path) -> dict[int, dict]:
    rows = {r["run_id"]: r for r in read_results(out).to_pylist()}
    return {k: {c: v for c, v in r.items() if c not in WHERE} for k, r in rows.items()}


def test_a_sweep_on_a_command_line_cluster_equals_the_local_cluster_row_by_row(tmp_path,
                                                                               cli_cluster):
    path = tmp_path / "spec.toml"
    path.write_text(SPEC)
    spec = load_spec(path)
    remote = run_sweep(spec, tmp_path / "cli", scheduler=cli_cluster, progress=False)
    local = run_sweep(spec, tmp_path / "local", workers=2, progress=False)
    assert remote.ran == local.ran == spec.n_runs == 6 and remote.failed == 0
    cli_rows, local_rows = _rows(tmp_path / "cli"), _rows(tmp_path / "local")
    assert sorted(cli_rows) == list(range(6))
    for run_id, row in local_rows.items():
        assert cli_rows[run_id] == row, run_id
    assert {r["engine"] for r in cli_rows.values()} == {"compiled"}
    workers = {r["worker"] for r in read_results(tmp_path / "cli").to_pylist()}
    assert len(workers) == 2                      # both command-line workers ran runs
