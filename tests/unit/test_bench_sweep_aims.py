"""bench_sweep.py tells the truth in its exit status: an aim it prints MISSED makes it exit 1."""

import importlib.util
import sys

import pytest

from smc_hil import REPO_ROOT


@pytest.fixture()
def b(monkeypatch):
    folder = str(REPO_ROOT / "benchmarks")  # a script: its own folder is on its path
    spec = importlib.util.spec_from_file_location("bench_sweep", f"{folder}/bench_sweep.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_sweep", module)  # its dataclasses look it up by name
    monkeypatch.syspath_prepend(folder)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("efficiency, overhead, status", [
    (0.95, 0.03, 0), (0.95, 0.05, 1), (0.89, 0.01, 1), (0.90, 0.049, 0)])
def test_the_exit_status_is_1_when_an_aim_is_missed(capsys, b, efficiency, overhead, status):
    rows = [b.Aim("parallel efficiency", efficiency, ">=", 0.90),
            b.Aim("overhead", overhead, "<", 0.05)]
    assert b.aims(rows) == status
    assert capsys.readouterr().out.count("MISSED") == (efficiency < 0.90) + (overhead >= 0.05)


def test_a_cost_in_seconds_is_shown_in_ms(capsys, b):
    assert b.aims([b.Aim("fixed cost per task", 0.00867, "<", 0.005, "ms")]) == 1
    assert "8.67 ms  aim < 5.00 ms: MISSED" in capsys.readouterr().out
