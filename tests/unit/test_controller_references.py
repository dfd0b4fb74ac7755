"""Reference generators: values and derivatives against finite differences."""

import math

import pytest

from controller.references import LambdaRef, PointToPoint, Reversing, Setpoint


@pytest.mark.parametrize("ref", [PointToPoint(4.0, 1.5), Reversing(0.2, 0.5, 0.5)])
@pytest.mark.parametrize("t", [0.3, 1.1, 2.7])
def test_derivatives_match_central_differences(ref, t):
    h = 1e-5
    lo, hi, mid = ref.at(t - h), ref.at(t + h), ref.at(t)
    for n in range(3):
        fd = (hi[n] - lo[n]) / (2 * h)
        assert fd == pytest.approx(mid[n + 1], rel=1e-6, abs=1e-8)


def test_point_to_point_starts_at_rest_and_reaches_the_notes_value_at_5s():
    assert PointToPoint(4.0, 1.5).at(0.0) == (0.0, 0.0, 0.0, 4.0 * 1.5 ** 3)
    assert PointToPoint(4.0, 1.5).at(5.0)[0] == pytest.approx(3.9189, abs=1e-4)


def test_reversing_starts_at_rest_and_reverses():
    ref = Reversing(0.0, 0.5, 0.5)
    assert ref.at(0.0)[:2] == (0.0, 0.0)
    assert ref.at(0.5)[1] > 0 > ref.at(1.5)[1]


@pytest.mark.parametrize("kind, t, expected", [
    ("constant", 9.0, (6.0, 0.0)),
    ("step", 0.9, (6.0, 0.0)),
    ("step", 1.0, (8.0, 0.0)),
    ("ramp", 1.5, (7.0, 2.0)),
    ("ramp", 3.0, (8.0, 0.0)),
])
def test_lambda_reference(kind, t, expected):
    assert LambdaRef(kind, 6.0, lambda_end=8.0, t_change=1.0, rate=2.0).at(t) == expected


def test_lambda_ramp_downwards_has_negative_rate():
    assert LambdaRef("ramp", 6.0, lambda_end=2.0, t_change=0.0, rate=2.0).at(1.0) == (4.0, -2.0)


def test_setpoint_is_constant():
    assert Setpoint(1.0).at(math.pi) == (1.0, 0.0, 0.0, 0.0)
