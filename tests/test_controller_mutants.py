"""Controller behaviour that the older tests let any mutant through (found with ``make mutation``).

Every expected value is computed by hand from the laws' equations (docstrings of
controller/laws.py and controller/suboptimal.py, the paper's sub-optimal algorithm in
/work/shared/notes/control-design.md), never read back from the code.
"""

from __future__ import annotations

import math

import pytest

from controller.laws import FirstOrderSMC, Limits, PIDLaw, SubOptimalLaw, SuperTwisting
from controller.suboptimal import ExtremumDetector, SubOptimal, SubOptimalParams

DT = 1e-3


# --- super-twisting: u = -k1 |s|^(1/2) sign(s) + w,  w' = -k2 sign(s) ---------------------------

@pytest.mark.parametrize("s_hold, s_back, w_frozen, u_back", [
    # s < 0 held: u = w + k1 wants to grow past hi = 1. Sample 0: w = 0, u = 0 + 1 = 1.0 is not
    # beyond the limit, so w integrates by k2 dt = 0.1. Sample 1: u would be 1.1 > hi, and
    # w' = +k2 pushes further out: w stays 0.1 however long s < 0 lasts.
    # s reverses to 0.25: u = w - k1 sqrt(0.25) = 0.1 - 0.5 = -0.4 at once
    # (a wound-up w = hi would give 1 - 0.5 = +0.5 and need 9 more samples to unwind).
    (-1.0, +0.25, +0.1, -0.4),
    (+1.0, -0.25, -0.1, +0.4),   # the mirror image at lo = -1
])
def test_super_twisting_w_freezes_at_the_first_saturated_sample(s_hold, s_back, w_frozen, u_back):
    law = SuperTwisting(k1=1.0, k2=100.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    for _ in range(1000):
        law.step(s_hold, 0.0, 0.0, DT)
    assert law.u == math.copysign(1.0, -s_hold)
    assert law.w == pytest.approx(w_frozen, abs=1e-12)
    assert law.step(s_back, 0.0, 0.0, DT) == pytest.approx(u_back, abs=1e-12)


def test_super_twisting_integrates_w_while_not_saturated():
    # no limits: w(k) = -k2 k dt sign(s), u = w - k1 sqrt|s| sign(s); s = -4 held for 3 samples:
    # u(0) = 0 + 2*2 = 4 (w is updated after u), then 4.5, 5.0; w = 1.5 afterwards
    law = SuperTwisting(k1=2.0, k2=500.0)
    law.reset(0.0)
    assert [law.step(-4.0, 0.0, 0.0, DT) for _ in range(3)] == pytest.approx([4.0, 4.5, 5.0])
    assert law.w == pytest.approx(1.5)


def test_super_twisting_direction_flips_both_terms():
    # direction -1 (force channel): u = +k1 sqrt|s| sign(s) + w, w' = +k2 sign(s)
    law = SuperTwisting(k1=2.0, k2=500.0, direction=-1.0)
    law.reset(1.0)
    assert law.step(4.0, 0.0, 0.0, DT) == pytest.approx(1.0 + 2.0 * 2.0)
    assert law.w == pytest.approx(1.0 + 500.0 * DT)


def test_super_twisting_reset_clips_w_and_u_to_the_limits():
    law = SuperTwisting(k1=1.0, k2=1.0, limits=Limits(-2.0, 2.0))
    law.reset(5.0)
    assert (law.w, law.u) == (2.0, 2.0)
    assert law.step(0.0, 0.0, 0.0, DT) == 2.0   # s = 0: neither term acts
