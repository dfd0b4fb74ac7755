"""Accuracy order (Levant): max |s1| in steady state vs the control period tau, on the FMU."""

import numpy as np
import pytest

from bridge.analysis.results import compute_metrics
from bridge.config.scenario import load_scenario
from bridge.sim.simulate import simulate

RATES_HZ = (1000.0, 2000.0, 4000.0, 8000.0)


def fitted_order(kind: str) -> float:
    """Slope of log max|s1| (t >= 1 s) against log tau over RATES_HZ, 2 s runs."""
    s1 = [compute_metrics(simulate(load_scenario("cartesian", [
        f"scenario.rate_hz={r}", "scenario.duration_s=2"]), kind)[0])["max_abs_s1_after_1s"]
          for r in RATES_HZ]
    return float(np.polyfit(np.log(1.0 / np.array(RATES_HZ)), np.log(s1), 1)[0])


@pytest.mark.slow
def test_suboptimal_is_second_order_accurate():
    assert fitted_order("suboptimal") >= 1.8


@pytest.mark.slow
def test_first_order_smc_is_first_order_accurate():
    assert fitted_order("smc1") == pytest.approx(1.0, abs=0.2)
