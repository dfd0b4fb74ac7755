"""bench_cia402_realtime judges issue 21 item 5's targets on what it measured, and says MISSED
for a figure it could not measure (a benchmark that tells the truth in its exit status)."""

import importlib.util

import pytest

from smc_hil import REPO_ROOT


@pytest.fixture
def bench(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO_ROOT / "benchmarks"))  # it imports bench_hil_realtime
    spec = importlib.util.spec_from_file_location(
        "bench_cia402_realtime", REPO_ROOT / "benchmarks" / "bench_cia402_realtime.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _medians(misses=10, lateness_p99_us=80.0, master_cpu_p50_us=90.0, exits=(0, 0, 0)):
    return {"deadlines": 10_000, "misses": misses, "lateness_p99_us": lateness_p99_us,
            "master_cpu_p50_us": master_cpu_p50_us, "exits": list(exits)}


@pytest.mark.parametrize("medians, missed", [
    (_medians(), 0),
    (_medians(misses=11), 1),                 # 0.1 % of 10 000 deadlines above a floor of 0
    (_medians(lateness_p99_us=100.5), 1),
    (_medians(master_cpu_p50_us=101.0), 1),
    (_medians(exits=(0, 5, 0)), 1),           # one run of three missed its deadlines
    (_medians(master_cpu_p50_us=None), 1),    # not measured (a tree without the figure)
])
def test_targets_count_what_they_print_missed(bench, capsys, medians, missed):
    assert bench.targets(0.0, medians) == missed
    assert capsys.readouterr().out.count("MISSED") == missed


def test_the_floor_raises_the_allowed_misses(bench, capsys):
    assert bench.targets(0.002, _medians(misses=30)) == 0  # (0.2 % + 0.1 %) of 10 000
    assert bench.targets(0.002, _medians(misses=31)) == 1


def test_medians_skip_a_run_without_the_figure_and_keep_every_exit(bench):
    runs = [{"exit": 0, "misses": 4}, {"exit": 5, "misses": None}, {"exit": 0, "misses": 8}]
    assert bench.medians(runs) == {"misses": 6.0, "exits": [0, 5, 0]}
