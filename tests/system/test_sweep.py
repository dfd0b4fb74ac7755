"""Sweeps on a real multi-process Dask LocalCluster with 2 workers (no in-process harness).

One cluster per module, reached by its address (the ``--scheduler`` path); the smoke spec runs
through ``smc-hil sweep`` with its own LocalCluster (the default path).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from sweep_specs import CRITERIA, faults_table

from bridge.analysis.results import compute_metrics
from bridge.config.scenario import load_scenario
from bridge.sim.simulate import ClosedLoop
from bridge.sweep import runner
from bridge.sweep.engine import local_cluster, part_files, payload_of, read_results, run_sweep, tasks_of
from bridge.sweep.spec import SWEEP_DIR, load_spec
from smc_hil import REPO_ROOT
from smc_hil.cli import main
from smc_hil.errors import UserError

SMALL = """
[sweep]
scenario = "cartesian"
seed = 5
draws = {draws}
[fixed.scenario]
duration_s = {duration}
rate_hz = 1000.0
[axes."suboptimal.V_M1"]
linspace = [40.0, 90.0, {n}]
[engine]
runs_per_task = 1
""" + CRITERIA
FAULTS = faults_table(loss_probability=0.05, corrupt_probability=0.02, delay_cycles=1,
                      command_jitter=0.1) + """
[axes."plant.m1"]
uniform = [0.9, 2.1]
"""


@pytest.fixture(scope="module")
def cluster():
    """The LocalCluster `smc-hil sweep` starts, 2 workers, reached by its address."""
    with local_cluster(2) as c:
        yield c.scheduler_address


def wait_for_two_workers(address: str) -> None:
    from dask.distributed import Client  # deferred: dask.distributed only where a cluster runs
    with Client(address) as client:
        client.wait_for_workers(2, timeout=60)


def spec_file(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def rows_by_id(out: Path) -> dict[int, dict]:
    table = read_results(out).to_pylist()
    ids = [r["run_id"] for r in table]
    assert len(ids) == len(set(ids)), f"duplicated rows: {sorted(ids)}"
    return {r["run_id"]: r for r in table}


def test_smoke_sweep_on_a_local_cluster_equals_simulate_bit_for_bit(tmp_path):
    out = tmp_path / "smoke"
    spec_path = SWEEP_DIR / "smoke.toml"
    assert main(["sweep", "--spec", str(spec_path), "--out", str(out), "--workers", "2",
                 "--no-progress"]) == 0
    spec = load_spec(spec_path)
    rows = rows_by_id(out)
    assert sorted(rows) == list(range(spec.n_runs)) and spec.n_runs == 12
    assert len({r["worker"] for r in rows.values()}) == 2          # both worker processes ran
    assert all(r["error"] is None for r in rows.values())
    assert {p.name for p in (out / "figures").iterdir()} >= {"converged.png", "accuracy_vs_tau.png"}
    for run in list(spec.runs())[1::5]:                            # three points, all controllers
        sc = load_scenario(spec.scenario, spec.overrides(run))
        loop = ClosedLoop(sc, spec.controller_of(run))
        loop.run()
        expected = runner.flatten({**compute_metrics(loop.valid_series()), **loop.metadata()})
        got = rows[run.run_id]
        assert got["controller"] == spec.controller_of(run)
        assert got["scenario.rate_hz"] == run.values["scenario.rate_hz"]
        # the workers' compiled loop equals the Python loop (the reference) bit for bit
        assert got["engine"] == "compiled" and expected["engine"] == "python"
        figures = {k: v for k, v in expected.items() if k not in ("wall_time_s", "engine")}
        assert {k: got[k] for k in figures} == figures


def test_the_sweeps_progress_is_one_updating_line_on_stderr(tmp_path):
    """The bar of the sweep alone: no worker's run shows a bar of its own (the workers' stderr
    is the terminal's too) and Dask logs nothing on the way."""
    spec = spec_file(tmp_path, SMALL.format(draws=1, duration=0.3, n=4))
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "sweep", "--spec", str(spec),
                           "--out", str(tmp_path / "out"), "--workers", "2", "--no-figures"],
                          capture_output=True, timeout=600, cwd=REPO_ROOT)
    err = proc.stderr.decode()                      # bytes: text mode would turn \r into \n
    assert proc.returncode == 0, err
    assert err.endswith("\n") and err.count("\n") == 1, repr(err)
    updates = err.strip("\n").split("\r")           # tqdm redraws the line after a \r
    assert "4/4 [" in updates[-1], repr(err)
    assert all("runs" in u for u in updates if u), repr(err)


def test_faulted_runs_are_the_same_on_the_cluster_and_in_process(tmp_path, cluster):
    address = cluster
    text = SMALL.format(draws=2, duration=0.3, n=2) + FAULTS
    spec = load_spec(spec_file(tmp_path, text))
    run_sweep(spec, tmp_path / "out", scheduler=address, progress=False)
    rows = rows_by_id(tmp_path / "out")
    local = runner.run_batch(payload_of(spec), tasks_of(spec, set()), spec.criteria)
    assert len(rows) == len(local) == 4
    for row in local:
        got = rows[row["run_id"]]
        assert got["channel.frames_lost"] > 0 or got["channel.frames_corrupted"] > 0
        same = {k: v for k, v in row.items() if k not in ("wall_s", "cpu_s", "wall_time_s", "worker")}
        assert {k: got[k] for k in same} == same


def test_a_worker_killed_mid_sweep_leaves_a_complete_dataset(tmp_path, cluster):
    address = cluster
    spec = load_spec(spec_file(tmp_path, SMALL.format(draws=1, duration=2.0, n=6)))
    killed = []

    def kill_a_busy_worker(client, written):
        if killed:
            return
        busy = [w for w, keys in client.processing().items() if keys]
        pids = client.run(os.getpid, workers=busy[:1])
        pid = next(iter(pids.values()))
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    summary = run_sweep(spec, tmp_path / "out", scheduler=address, progress=False,
                        on_batch=kill_a_busy_worker)
    assert killed
    rows = rows_by_id(tmp_path / "out")
    assert sorted(rows) == list(range(6)) and summary.ran == 6
    assert [r["error"] for r in rows.values() if r["error"]] == []
    wait_for_two_workers(address)                 # the nanny restarted it for the next test


class Interrupt(KeyboardInterrupt):
    pass


def test_resume_runs_only_what_an_interrupted_sweep_left(tmp_path, cluster):
    address = cluster
    wait_for_two_workers(address)
    spec = load_spec(spec_file(tmp_path, SMALL.format(draws=1, duration=0.3, n=8)))
    out = tmp_path / "out"

    def ctrl_c(client, written):
        if written >= 3:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_sweep(spec, out, scheduler=address, progress=False, on_batch=ctrl_c)
    first = rows_by_id(out)                                  # a valid partial dataset
    assert 3 <= len(first) < 8
    assert not list((out / "results").glob("*.tmp"))
    with pytest.raises(UserError, match="already holds a sweep.*--resume"):
        run_sweep(spec, out, scheduler=address, progress=False)
    parts_before = set(part_files(out))
    summary = run_sweep(spec, out, scheduler=address, progress=False, resume=True)
    assert (summary.present, summary.ran) == (len(first), 8 - len(first))
    new_ids = set(read_ids(set(part_files(out)) - parts_before))
    assert new_ids == set(range(8)) - set(first)
    assert sorted(rows_by_id(out)) == list(range(8))
    again = run_sweep(spec, out, scheduler=address, progress=False, resume=True)
    assert again.ran == 0 and again.present == 8


def read_ids(paths) -> list[int]:
    import pyarrow.parquet as pq  # deferred: pyarrow only where parquet is read
    return [i for p in paths for i in pq.read_table(p, columns=["run_id"]).column("run_id").to_pylist()]


def test_resume_refuses_another_spec(tmp_path, cluster):
    address = cluster
    out = tmp_path / "out"
    run_sweep(load_spec(spec_file(tmp_path, SMALL.format(draws=1, duration=0.1, n=1), "a.toml")),
              out, scheduler=address, progress=False)
    other = load_spec(spec_file(tmp_path, SMALL.format(draws=1, duration=0.1, n=2), "b.toml"))
    with pytest.raises(UserError, match="holds a sweep of another spec"):
        run_sweep(other, out, scheduler=address, progress=False, resume=True)


def test_sweep_plot_draws_a_heatmap_with_log_axes(tmp_path, cluster):
    address = cluster
    text = SMALL.format(draws=1, duration=0.1, n=2) + '[axes."plant.h_internal"]\nlogspace = [1e-5, 1e-4, 2]\n'
    run_sweep(load_spec(spec_file(tmp_path, text)), tmp_path / "o", scheduler=address, progress=False)
    png = tmp_path / "map.png"
    assert main(["sweep-plot", str(tmp_path / "o"), "--x", "suboptimal.V_M1", "--y",
                 "plant.h_internal", "--metric", "final_q1", "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["sweep-plot", str(tmp_path / "o"), "--x", "suboptimal.V_M1", "--y",
                 "plant.nope", "--metric", "final_q1"]) == 2


def test_failed_runs_are_rows_and_any_parquet_reader_reads_the_dataset(tmp_path, cluster):
    import pandas as pd  # deferred: pandas (the acceptance extra) only where a table is read
    address = cluster
    text = SMALL.format(draws=1, duration=0.1, n=1) + '[axes."plant.mu"]\nvalues = [0.3, 0.1]\n'
    summary = run_sweep(load_spec(spec_file(tmp_path, text)), tmp_path / "o", scheduler=address,
                        progress=False)
    assert (summary.ran, summary.failed) == (2, 1)
    df = pd.read_parquet(tmp_path / "o" / "results").sort_values("run_id")  # one part per run
    assert df["error"].iloc[0].startswith("PlantError") and pd.isna(df["error"].iloc[1])
    assert pd.isna(df["final_q1"].iloc[0]) and df["final_q1"].iloc[1] > 0
