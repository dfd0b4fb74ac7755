"""Acceptance: realtime deadlines, the limit being the config's ``timing.max_miss_fraction``.

Wall-clock paced, so the verdict depends on the machine: on a loaded one it fails and says how
many cycles missed (``-m "not realtime"`` leaves it out there).
"""

import pytest

from smc_hil.acceptance import assert_deadlines

#: The realtime config of hil.run() here; --hil-bus still aims it at another bus.
CONFIG = "hil_configs/realtime.toml"


@pytest.mark.realtime
def test_realtime_deadlines_within_max_miss_fraction(hil):
    run = hil.run(config=CONFIG, duration=1.5)
    assert_deadlines(run)   # per side: misses <= timing.max_miss_fraction of its cycles
