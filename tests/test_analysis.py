"""femvesicle.analysis on synthetic diagnostics with known answers."""
import math

import numpy as np
import pytest

from femvesicle import analysis


def test_steady_angle_of_an_exponential_approach():
    t = np.linspace(0, 10, 401)
    th = 20 * (1 - np.exp(-t))
    s = analysis.steady_angle(t, th, t_from=6.0)
    assert s.mean == pytest.approx(20 * (1 - np.exp(-t[t >= 6]).mean()), rel=1e-12)
    assert 0 < s.drift < 20 * math.exp(-6)  # the slope decays like e^{-t}
    assert s.spread == pytest.approx(20 * (math.exp(-6) - math.exp(-10)), rel=1e-2)
    assert s.converged(drift_tol=0.1, spread_tol=0.1)
    assert not analysis.steady_angle(t, th, t_from=0.5).converged(0.1, 0.1)


def test_rotation_rate_through_the_branch_cut():
    t = np.linspace(0, 20, 801)
    a = (170 - np.degrees(0.4 * t) + 180) % 360 - 180  # clockwise, wraps many times
    assert analysis.rotation_rate(t, a, t_from=2.0) == pytest.approx(-0.4, rel=1e-10)


def test_material_rate_is_relative_to_the_long_axis():
    t = np.linspace(0, 10, 401)
    theta = np.full_like(t, 25.0)
    ld = (25 - np.degrees(0.3 * t) + 180) % 360 - 180
    assert analysis.material_rate(t, theta, ld, 1.0) == pytest.approx(-0.3, rel=1e-10)
    # a rigidly rotating patch at the tip of a rotating shape: no tank treading
    assert analysis.material_rate(t, ld, ld, 1.0) == pytest.approx(0.0, abs=1e-12)


def test_nan_windows_are_errors():
    t = np.linspace(0, 1, 11)
    with pytest.raises(ValueError, match="NaN"):
        analysis.steady_angle(t, np.full(11, np.nan), 0.5)
    with pytest.raises(ValueError, match="fewer than 3"):
        analysis.steady_angle(t, np.zeros(11), 0.95)


def test_unwrap_axis_follows_a_tumbling_axis():
    """θ of an axis is given in (−90, 90]: a steady clockwise turn of 10° per row from
    45° wraps at −90° to +90°; unwrapped it keeps decreasing, and a direction angle
    (period 360) is unchanged by the default."""
    true = 45.0 - 10.0 * np.arange(30)
    wrapped = (true + 90.0) % 180.0 - 90.0
    assert np.any(np.diff(wrapped) > 0)
    assert np.allclose(analysis.unwrap_axis_deg(wrapped), true)
    direction = (true + 180.0) % 360.0 - 180.0
    assert np.allclose(analysis.unwrap_deg(direction), true)
