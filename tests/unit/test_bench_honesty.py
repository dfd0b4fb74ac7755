"""`make bench` tells the truth in its exit status (issue 22, item 14): a benchmark that prints
a MISSED target exits 1, and `make bench` exits non-zero when any benchmark did, after running
them all."""

import importlib.util
import shutil
import subprocess
import sys

import pytest

from smc_hil import REPO_ROOT


def _bench_hil_realtime():
    folder = str(REPO_ROOT / "benchmarks")  # a script: its own folder is on its path
    spec = importlib.util.spec_from_file_location("bench_hil_realtime", f"{folder}/bench_hil_realtime.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, folder)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    return module


FLOOR = {"deadline_misses": 0, "lateness": {"p99_us": 3.0}}


def _results(round_trip_p50_us: float) -> dict:
    return {"smc-dbc classic": {
        "cycles": 10_000, "deadline_misses_by_side": {"plant": 0},
        "lateness_us": {"p99_us": 5.0}, "round_trip_us": {"p50_us": round_trip_p50_us,
                                                          "p99_us": 400.0},
        "controller_cycle_cpu_us": {"p50_us": 20.0}},
        "cia402 (loop SYNC)": {"cia402_sync": {"sync_lateness_us": {"p99_us": 50.0}}}}


@pytest.mark.parametrize("p50_us, missed", [(120.0, 0), (480.0, 1)])
def test_targets_count_what_they_print_missed(capsys, p50_us, missed):
    assert _bench_hil_realtime()._targets(FLOOR, _results(p50_us)) == missed
    assert capsys.readouterr().out.count("MISSED") == missed


def test_a_run_that_measured_nothing_is_a_missed_target(capsys):
    assert _bench_hil_realtime()._targets(FLOOR, {"smc-dbc classic": {"error": "exit 4"}}) == 1
    assert "MISSED" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_make_bench_runs_every_benchmark_and_fails_if_one_failed(tmp_path):
    (tmp_path / "bench_a.py").write_text("print('a ran'); raise SystemExit(1)\n")
    (tmp_path / "bench_b.py").write_text("print('b ran')\n")
    proc = subprocess.run(["make", "-C", str(REPO_ROOT), "-o", ".venv/.installed", "bench",
                           f"BENCHES={tmp_path / 'bench_a.py'} {tmp_path / 'bench_b.py'}"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "a ran" in proc.stdout and "b ran" in proc.stdout  # b ran after a failed
    assert f"bench: failed or missed a target: {tmp_path / 'bench_a.py'}" in proc.stdout
