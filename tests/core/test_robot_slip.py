"""Slip profiles and measurements (tubempc.robot.slip)."""

import numpy as np
import pytest

from tubempc.robot.slip import SLIP_MAX, SlipProfile, abrupt, measure, smooth


@pytest.mark.parametrize("mean, spread", [(0.16, 0.04), (0.10, 0.05), (0.3, 0.05)])
def test_smooth(mean, spread):
    s = smooth(3, 300, mean, spread)
    assert len(s) == 300
    for i in (s.i_R, s.i_L):
        assert i.mean() == pytest.approx(mean, abs=1e-12)
        assert i.min() >= max(0.0, mean - spread - 1e-12) and i.max() <= mean + spread + 1e-12
        assert np.abs(i - mean).max() == pytest.approx(spread)
        assert np.abs(np.diff(i)).max() < 0.2 * spread  # smooth
    assert s.mean == pytest.approx(mean)
    assert not np.array_equal(s.i_R, s.i_L)


def test_abrupt_has_jumps_and_exact_mean():
    s = abrupt(1, 400, 0.10, 0.05, n_jumps=4)
    for i in (s.i_R, s.i_L):
        assert i.mean() == pytest.approx(0.10, abs=1e-12)
        assert 0.0 <= i.min() and i.max() <= SLIP_MAX
        assert np.count_nonzero(np.diff(i)) <= 4
    assert np.count_nonzero(np.diff(s.i_R) != 0) >= 3


def test_deterministic():
    np.testing.assert_array_equal(smooth(4, 50).i_R, smooth(4, 50).i_R)
    assert not np.array_equal(smooth(4, 50).i_R, smooth(5, 50).i_R)
    np.testing.assert_array_equal(abrupt(4, 50).i_L, abrupt(4, 50).i_L)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"T": 0}, "T"),
        ({"mean": 0.33, "spread": 0.05}, "mean"),
        ({"mean": 0.02, "spread": 0.05}, "mean"),
        ({"spread": -0.1}, "spread"),
    ],
)
def test_bad_arguments(kwargs, match):
    args = {"seed": 0, "T": 10, "mean": 0.1, "spread": 0.05} | kwargs
    with pytest.raises(ValueError, match=match):
        smooth(**args)


def test_measure_noise_and_clipping():
    rng = np.random.default_rng(0)
    s = smooth(0, 2000, 0.16, 0.04)
    m = measure(s, rng, 0.01)
    assert m.shape == (2000, 2)
    assert np.std(m - s.as_array()) == pytest.approx(0.01, rel=0.05)
    assert np.all(measure(np.array([0.0, 0.89]), rng, 1.0) >= 0.0)
    assert np.all(measure(np.full((100, 2), 0.89), rng, 1.0) <= 0.9)
    np.testing.assert_array_equal(measure(np.array([0.1, 0.2]), rng, 0.0), [0.1, 0.2])


def test_profile_validation_and_at():
    s = SlipProfile(np.arange(3) * 0.35, [0.1, 0.2, 0.3], [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(s.at(1), [0.2, 0.1])
    np.testing.assert_array_equal(s.at(10), [0.3, 0.2])
    with pytest.raises(ValueError):
        SlipProfile([0.0], [1.0], [0.0])
    with pytest.raises(ValueError):
        SlipProfile([0.0, 1.0], [0.1], [0.1])
