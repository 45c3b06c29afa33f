"""Tests of kc_ros.core.metrics: eta of eq. (13), effective lag, the text table."""

import numpy as np
import pytest

from kc_ros.core.metrics import effective_lag, eta, format_eta_table
from kc_ros.studies.benchmark import fourbar_truth, frame_times


@pytest.fixture
def signals():
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 2.0, 201)
    true = np.column_stack([np.sin(2.0 * np.pi * t), 3.0 + t ** 2, rng.normal(size=t.size)])
    return t, true


def test_eta_analytic_cases(signals):
    _, true = signals
    np.testing.assert_allclose(eta(true, true), 0.0, atol=0)
    np.testing.assert_allclose(eta(true, np.zeros_like(true)), 100.0, rtol=1e-14)
    np.testing.assert_allclose(eta(true, 1.1 * true), 10.0, rtol=1e-12)
    np.testing.assert_allclose(eta(true, 0.5 * true), 50.0, rtol=1e-12)
    assert eta(true, true).shape == (3,)


def test_eta_is_per_column_along_axis(signals):
    _, true = signals
    est = true * np.array([1.0, 1.1, 0.0])
    np.testing.assert_allclose(eta(true, est), [0.0, 10.0, 100.0], atol=1e-12)
    np.testing.assert_allclose(eta(true.T, est.T, axis=1), [0.0, 10.0, 100.0], atol=1e-12)
    np.testing.assert_allclose(eta(true.T, est.T, axis=-1), [0.0, 10.0, 100.0], atol=1e-12)
    scalar = eta(true[:, 1], 1.1 * true[:, 1])
    assert scalar.shape == () and float(scalar) == pytest.approx(10.0)
    # the formula itself, on a residual that is not proportional
    est = true + 0.01
    expected = 100.0 * np.sqrt(np.sum(0.01 ** 2 * np.ones_like(true), axis=0)
                               / np.sum(true ** 2, axis=0))
    np.testing.assert_allclose(eta(true, est), expected, rtol=1e-12)


def test_eta_zero_signal_is_nan(signals):
    _, true = signals
    true = true.copy()
    true[:, 0] = 0.0
    true[:, 2] = 1e-20 * np.sin(np.arange(true.shape[0]))   # round-off, not a signal
    result = eta(true, true + 0.1)
    assert np.isnan(result[0]) and np.isnan(result[2])
    assert np.isfinite(result[1])
    assert np.all(np.isnan(eta(np.zeros((5, 2)), np.ones((5, 2)))))


def test_eta_crank_acceleration_is_na():
    truth = fourbar_truth(frame_times())
    result = eta(truth.qdd, truth.qdd + 0.5)
    assert np.isnan(result[4])                  # constant crank speed
    assert np.all(np.isfinite(np.delete(result, 4)))


def test_eta_validation():
    with pytest.raises(ValueError, match=r'same shape, got \(3,\) and \(4,\)'):
        eta(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match='at least one dimension'):
        eta(1.0, 1.0)
    with pytest.raises(ValueError, match='axis 2 is out of range'):
        eta(np.ones((3, 2)), np.ones((3, 2)), axis=2)
    with pytest.raises(ValueError, match='no samples along axis 0'):
        eta(np.ones((0, 2)), np.ones((0, 2)))


def test_effective_lag_of_shifted_sine():
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    lag = 0.0237
    true = np.sin(2.0 * np.pi * t)
    est = np.sin(2.0 * np.pi * (t - lag))
    assert effective_lag(t, true, est, max_lag=0.1) == pytest.approx(lag, abs=1e-3)
    # columns, each with its own lag; whole-sample lags exactly
    lags = np.array([0.0, 0.01, 0.0237, 0.0451])
    true = np.column_stack([np.sin(2.0 * np.pi * t + k) for k in range(4)])
    est = np.column_stack([np.sin(2.0 * np.pi * (t - d) + k) for k, d in enumerate(lags)])
    found = effective_lag(t, true, est, max_lag=0.1)
    assert found.shape == (4,)
    np.testing.assert_allclose(found, lags, atol=1e-3)
    assert isinstance(effective_lag(t, true[:, 0], true[:, 0], 0.1), float)
    assert effective_lag(t, true[:, 0], true[:, 0], 0.1) == pytest.approx(0.0, abs=1e-6)


def test_effective_lag_clips_to_range():
    t = np.arange(0.0, 2.0 + 1e-9, 0.01)
    true = np.sin(2.0 * np.pi * t)
    leading = np.sin(2.0 * np.pi * (t + 0.03))
    assert effective_lag(t, true, leading, max_lag=0.1) == 0.0
    late = np.sin(2.0 * np.pi * (t - 0.2))
    assert effective_lag(t, true, late, max_lag=0.05) == pytest.approx(0.05)


def test_effective_lag_validation():
    t = np.arange(0.0, 1.0, 0.01)
    y = np.sin(t)
    with pytest.raises(ValueError, match='uniformly spaced'):
        effective_lag(t ** 2, y, y, 0.05)
    with pytest.raises(ValueError, match='one time per sample'):
        effective_lag(t[:-1], y, y, 0.05)
    with pytest.raises(ValueError, match='same shape'):
        effective_lag(t, y, y[:-1], 0.05)
    with pytest.raises(ValueError, match='max_lag must be non-negative'):
        effective_lag(t, y, y, -0.01)
    with pytest.raises(ValueError, match='below half the record'):
        effective_lag(t, y, y, 0.6)
    with pytest.raises(ValueError, match='finite'):
        effective_lag(t, y, np.where(t > 0.5, np.nan, y), 0.05)
    with pytest.raises(ValueError, match='at least 3 samples'):
        effective_lag(t[:2], y[:2], y[:2], 0.0)


def test_format_eta_table():
    text = format_eta_table([('KC', [7.4123, np.nan, 70.5]), ('KCP', [3.59, 0.5, None])],
                            ['P1.x', 'crank', 'rocker'], label_header='method')
    lines = text.split('\n')
    assert lines[0].split() == ['method', 'P1.x', 'crank', 'rocker']
    assert set(lines[1]) == {'-'}
    assert lines[2].split() == ['KC', '7.41', 'n/a', '70.50']
    assert lines[3].split() == ['KCP', '3.59', '0.50', 'n/a']
    assert len({len(line) for line in lines}) == 1          # aligned columns
    assert not text.endswith('\n')
    with pytest.raises(ValueError, match="row 'KC' has 2 values for 3 columns"):
        format_eta_table([('KC', [1.0, 2.0])], ['a', 'b', 'c'])
