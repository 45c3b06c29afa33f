"""
Tests of kc_ros.core.tuning: the zero-lag Butterworth, its derivatives and Winter's
residual analysis.

Oracles: sinusoids through the filter (unit gain and zero phase well below the cut-off,
1/sqrt(2) exactly at it, the double pass's -3 dB point, near zero far above it), the analytic
derivatives of a sinusoid, and synthetic records of known band and known white-noise SD.
"""

import math

import numpy as np
import pytest

from kc_ros.core.tuning import (butter_zero_lag, default_frequencies, design_frequency,
                                residual_analysis, ResidualAnalysis, zero_lag_derivatives)

H = 0.01                     # 100 Hz
TOP_HZ = 2.6                 # highest frequency of the synthetic signal
AMPLITUDE = 0.1


def sine_fit(t, y, f):
    """Amplitude and phase (radians) of the least-squares sinusoid of frequency f."""
    M = np.column_stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t)])
    s, c = np.linalg.lstsq(M, y, rcond=None)[0]
    return math.hypot(s, c), math.atan2(c, s)


def band_signal(rng, n_frames=500, n_columns=3):
    """Sums of three sinusoids (0.8, 1.7, 2.6 Hz, amplitude 0.1 at most), random phases."""
    t = np.arange(n_frames) * H
    columns = []
    for _ in range(n_columns):
        phase = rng.uniform(0.0, 2 * np.pi, 3)
        columns.append(AMPLITUDE * (np.sin(2 * np.pi * 0.8 * t + phase[0])
                                    + 0.5 * np.sin(2 * np.pi * 1.7 * t + phase[1])
                                    + 0.3 * np.sin(2 * np.pi * TOP_HZ * t + phase[2])))
    return np.column_stack(columns)


# --- butter_zero_lag ----------------------------------------------------------------------

@pytest.mark.parametrize('order, fc', [(1, 250.0), (2, 50.0), (4, 50.0)])
def test_passband_unit_gain_and_zero_lag(order, fc):
    # 5 Hz; the first-order filter rolls off gently (0.4 % down at fc / 10), so fc / 50
    h, f = 0.001, 5.0
    t = np.arange(20000) * h
    y = butter_zero_lag(np.sin(2 * np.pi * f * t), h, fc, order)
    mid = slice(5000, 15000)
    amplitude, phase = sine_fit(t[mid], y[mid], f)
    assert abs(amplitude - 1.0) < 1e-3
    assert abs(phase) < 1e-6
    assert np.max(np.abs(y[mid] - np.sin(2 * np.pi * f * t[mid]))) < 1e-3


@pytest.mark.parametrize('order', [1, 2, 4])
@pytest.mark.parametrize('fc', [5.0, 100.0, 400.0])
def test_double_pass_is_minus_3db_at_the_cutoff(fc, order):
    # 400 Hz at 1 kHz checks the correction in the pre-warped domain, not only at low fc h.
    h = 0.001
    t = np.arange(20000) * h
    y = butter_zero_lag(np.sin(2 * np.pi * fc * t), h, fc, order)
    mid = slice(5000, 15000)
    amplitude, phase = sine_fit(t[mid], y[mid], fc)
    assert abs(amplitude * math.sqrt(2.0) - 1.0) < 0.02
    assert abs(phase) < 1e-6


def test_design_frequency_of_the_4th_order_zero_lag_filter():
    # Winter's correction C = (2^(1/2) - 1)^(1/4) = 0.802, applied to tan(pi fc h).
    C = (math.sqrt(2.0) - 1.0) ** 0.25
    assert C == pytest.approx(0.802, abs=5e-4)
    fd = design_frequency(6.0, H, 2)
    assert math.tan(math.pi * fd * H) == pytest.approx(math.tan(math.pi * 0.06) / C, 1e-12)
    assert design_frequency(49.0, H, 2) < 50.0


def test_stopband_at_five_times_the_cutoff():
    t = np.arange(1000) * H
    y = butter_zero_lag(np.sin(2 * np.pi * 30.0 * t), H, 6.0)
    assert np.max(np.abs(y[100:-100])) < 0.01


def test_shapes_and_short_records():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(200)
    X = rng.standard_normal((200, 4))
    assert butter_zero_lag(x, H, 6.0).shape == (200,)
    assert butter_zero_lag(X, H, 6.0).shape == (200, 4)
    # column by column is the same as all at once
    np.testing.assert_allclose(butter_zero_lag(X, H, 6.0)[:, 2], butter_zero_lag(X[:, 2], H, 6.0),
                               rtol=0, atol=1e-14)
    # shorter than the default pad (9 samples): the pad is clamped, constants pass unchanged
    np.testing.assert_allclose(butter_zero_lag(np.full((5, 2), 3.0), H, 6.0), 3.0, atol=1e-12)


def test_butter_validation():
    X = np.zeros((100, 3))
    X[40, 1] = np.nan
    X[10, 2] = np.inf
    with pytest.raises(ValueError, match=r'column\(s\) \[1, 2\] contain NaN'):
        butter_zero_lag(X, H, 6.0)
    with pytest.raises(ValueError, match=r'X contains NaN or infinity \(1 samples\)'):
        butter_zero_lag(X[:, 1], H, 6.0)
    with pytest.raises(ValueError, match=r'cutoff_hz 50 Hz must be below the Nyquist frequency '
                                         r'50 Hz'):
        butter_zero_lag(np.zeros(100), H, 50.0)
    with pytest.raises(ValueError, match=r'cutoff_hz 80 Hz .* Nyquist frequency 50 Hz'):
        butter_zero_lag(np.zeros(100), H, 80.0)
    with pytest.raises(ValueError, match=r'cutoff_hz must be a finite number > 0 .*got -1'):
        butter_zero_lag(np.zeros(100), H, -1.0)
    with pytest.raises(ValueError, match=r'cutoff_hz .* got nan'):
        butter_zero_lag(np.zeros(100), H, float('nan'))
    with pytest.raises(ValueError, match=r'h \(sample interval, s\) .* got 0'):
        butter_zero_lag(np.zeros(100), 0, 6.0)
    with pytest.raises(ValueError, match=r'h \(sample interval, s\) .* got inf'):
        butter_zero_lag(np.zeros(100), float('inf'), 6.0)
    with pytest.raises(ValueError, match=r'order .* integer >= 1, got 0'):
        butter_zero_lag(np.zeros(100), H, 6.0, order=0)
    with pytest.raises(ValueError, match=r'order .* got 2.5'):
        butter_zero_lag(np.zeros(100), H, 6.0, order=2.5)
    with pytest.raises(ValueError, match=r'shape \(n_frames,\) or \(n_frames, n_columns\), '
                                         r'got shape \(10, 2, 3\)'):
        butter_zero_lag(np.zeros((10, 2, 3)), H, 6.0)
    with pytest.raises(ValueError, match=r'at least 3 frames, got 2'):
        butter_zero_lag(np.zeros(2), H, 6.0)
    with pytest.raises(ValueError, match=r'no columns \(shape \(10, 0\)\)'):
        butter_zero_lag(np.zeros((10, 0)), H, 6.0)


# --- zero_lag_derivatives -------------------------------------------------------------------

def test_derivatives_of_a_sinusoid():
    t = np.arange(1000) * H
    w = 2 * np.pi * 1.0
    X = np.column_stack([np.sin(w * t), 0.5 * np.cos(w * t)])
    V_true = np.column_stack([w * np.cos(w * t), -0.5 * w * np.sin(w * t)])
    A_true = -w ** 2 * X
    Xf, V, A = zero_lag_derivatives(X, H, 6.0)
    assert Xf.shape == V.shape == A.shape == X.shape
    inner = slice(50, -50)

    def rms_error(est, true):
        return np.sqrt(np.mean((est[inner] - true[inner]) ** 2) / np.mean(true[inner] ** 2))

    assert rms_error(Xf, X) < 1e-3
    assert rms_error(V, V_true) < 0.01
    assert rms_error(A, A_true) < 0.01
    # A is the same difference operator applied to V
    np.testing.assert_allclose(A, np.gradient(V, H, axis=0, edge_order=2), rtol=0, atol=1e-12)
    _, v1, a1 = zero_lag_derivatives(X[:, 0], H, 6.0)
    np.testing.assert_allclose(v1, V[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a1, A[:, 0], rtol=0, atol=1e-12)


def test_derivatives_validation():
    with pytest.raises(ValueError, match=r'Nyquist frequency 50 Hz'):
        zero_lag_derivatives(np.zeros(100), H, 60.0)
    with pytest.raises(ValueError, match=r'column\(s\) \[0\] contain NaN'):
        zero_lag_derivatives(np.full((100, 1), np.nan), H, 6.0)


# --- residual_analysis ----------------------------------------------------------------------

# Measured on seeds 0-49 (3 columns, 500 frames): noise_sd / sigma 0.94-1.09 (one column's
# noise_rms 0.87-1.17) for both sigmas: the intercept is the noise SD; cutoff_hz 4.4-5.4 Hz for
# sigma = 0.002 and 2.9-4.1 Hz for sigma = 0.01 (one column's 2.76-5.9 Hz).
@pytest.mark.parametrize('sigma, band', [(0.002, (4.0, 7.0)), (0.01, (TOP_HZ, 4.5))])
@pytest.mark.parametrize('seed', [3, 11])
def test_noise_and_cutoff_of_a_band_limited_signal(seed, sigma, band):
    rng = np.random.default_rng(seed)
    S = band_signal(rng)
    X = S + sigma * rng.standard_normal(S.shape)
    result = residual_analysis(X, H)
    assert isinstance(result, ResidualAnalysis)
    assert result.frequencies.shape == (90,)
    assert result.residuals.shape == (90, 3)
    assert result.noise_rms.shape == result.cutoffs_hz.shape == (3,)
    assert result.skipped == ()
    assert abs(result.noise_sd / sigma - 1.0) < 0.2
    np.testing.assert_array_less(np.abs(result.noise_rms / sigma - 1.0), 0.2)
    assert band[0] < result.cutoff_hz < band[1]
    np.testing.assert_array_less(TOP_HZ, result.cutoffs_hz)
    assert result.cutoff_hz == np.median(result.cutoffs_hz)
    # by definition: the residual at the chosen cut-off is the noise RMS
    for j in range(3):
        r = np.interp(result.cutoffs_hz[j], result.frequencies, result.residuals[:, j])
        assert r == pytest.approx(result.noise_rms[j], rel=1e-9)


def test_intercept_is_the_sd_of_white_noise():
    # Pure white noise: the residual curve is noise from 0 Hz on and the line's intercept is
    # its SD (1.02 sigma in expectation); the cut-off is the bottom of the grid.
    rng = np.random.default_rng(5)
    sigma = 0.3
    result = residual_analysis(sigma * rng.standard_normal((2000, 4)), H)
    np.testing.assert_allclose(result.noise_rms / sigma, 1.0, atol=0.08)
    np.testing.assert_allclose(result.cutoffs_hz, result.frequencies[0])


def test_more_noise_lowers_the_cutoff():
    rng = np.random.default_rng(7)
    S = band_signal(rng)
    Z = rng.standard_normal(S.shape)
    cutoffs = [residual_analysis(S + sigma * Z, H).cutoffs_hz for sigma in (0.001, 0.003, 0.01)]
    assert np.all(np.diff(np.array(cutoffs), axis=0) <= 0)


def test_constant_and_short_columns_are_skipped():
    rng = np.random.default_rng(9)
    S = band_signal(rng, n_columns=2)
    X = np.column_stack([S[:, 0], np.full(500, 1.5), S[:, 1], np.full(500, np.nan),
                         np.zeros(500)])
    X[:, [0, 2]] += 0.002 * rng.standard_normal((500, 2))
    X[:481, 4] = np.nan          # 19 finite samples
    X[481:, 4] = rng.standard_normal(19)
    result = residual_analysis(X, H)
    assert result.skipped == ((1, 'constant'), (3, 'too_few_samples'), (4, 'too_few_samples'))
    for field in (result.noise_rms, result.cutoffs_hz):
        assert np.all(np.isnan(field[[1, 3, 4]]))
        assert np.all(np.isfinite(field[[0, 2]]))
    assert np.all(np.isnan(result.residuals[:, [1, 3, 4]]))
    assert result.cutoff_hz == np.median(result.cutoffs_hz[[0, 2]])
    assert abs(result.noise_sd / 0.002 - 1.0) < 0.2


def test_nothing_to_analyse():
    with pytest.raises(ValueError, match=r'no column of X \(shape \(100, 2\)\) can be analysed'):
        residual_analysis(np.column_stack([np.full(100, 2.0), np.zeros(100)]), H)
    with pytest.raises(ValueError, match=r"skipped: \[\(0, 'too_few_samples'\)\]"):
        residual_analysis(np.full(100, np.nan), H)
    with pytest.raises(ValueError, match=r"skipped: \[\(0, 'constant'\)\]"):
        residual_analysis(np.full(100, 1.0) + np.arange(100) * 1e-12, H)


def test_gaps_are_filled_and_ends_trimmed():
    rng = np.random.default_rng(13)
    sigma = 0.002
    S = band_signal(rng, n_frames=600, n_columns=3)
    X = S + sigma * rng.standard_normal(S.shape)
    clean = residual_analysis(X, H)
    G = X.copy()
    G[:25, 0] = np.nan           # leading
    G[200:215, 0] = np.nan       # interior runs
    G[400:404, 1] = np.nan
    G[-30:, 2] = np.nan          # trailing
    gappy = residual_analysis(G, H)
    assert gappy.skipped == ()
    assert np.all(np.isfinite(gappy.residuals))
    assert abs(gappy.noise_sd / sigma - 1.0) < 0.2
    np.testing.assert_allclose(gappy.cutoffs_hz, clean.cutoffs_hz, rtol=0.15)
    # the trimmed column is the trimmed record itself
    alone = residual_analysis(X[:-30, 2], H)
    np.testing.assert_allclose(gappy.residuals[:, 2], alone.residuals[:, 0], rtol=1e-12)


def test_one_dimensional_input_and_custom_grid():
    rng = np.random.default_rng(17)
    x = band_signal(rng, n_columns=1)[:, 0] + 0.002 * rng.standard_normal(500)
    grid = np.arange(1.0, 46.0, 1.0)
    result = residual_analysis(x, H, frequencies=grid)
    assert result.residuals.shape == (45, 1)
    np.testing.assert_array_equal(result.frequencies, grid)
    assert TOP_HZ < result.cutoff_hz < 7.0
    assert result.cutoff_hz == result.cutoffs_hz[0]
    # the default grid: 0.5 Hz steps to 45 Hz at 100 Hz
    np.testing.assert_allclose(default_frequencies(H), 0.5 * np.arange(1, 91))


def test_residual_analysis_validation():
    x = np.random.default_rng(0).standard_normal(100)
    with pytest.raises(ValueError, match=r'below the Nyquist frequency 50 Hz .* highest cut-off '
                                         r'of 50 Hz'):
        residual_analysis(x, H, frequencies=np.linspace(1.0, 50.0, 10))
    with pytest.raises(ValueError, match=r'strictly increasing'):
        residual_analysis(x, H, frequencies=[1.0, 3.0, 2.0, 4.0])
    with pytest.raises(ValueError, match=r'> 0'):
        residual_analysis(x, H, frequencies=[0.0, 1.0, 2.0, 4.0])
    with pytest.raises(ValueError, match=r'at least 4 cut-offs, got shape \(3,\)'):
        residual_analysis(x, H, frequencies=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match=r'at least 3 cut-offs in the upper half .* got 1'):
        residual_analysis(x, H, frequencies=[1.0, 2.0, 3.0, 40.0])
    with pytest.raises(ValueError, match=r'h \(sample interval, s\) .* got -0.01'):
        residual_analysis(x, -0.01)
    with pytest.raises(ValueError, match=r'order .* got True'):
        residual_analysis(x, H, order=True)
    with pytest.raises(ValueError, match=r'got shape \(\)'):
        residual_analysis(1.0, H)


def test_noise_level_of_a_noiseless_signal_is_not_negative():
    # The clean four-bar's markers (100 frames): the fitted intercepts (noise_rms) are
    # mostly just below zero (measured: median -5.9e-5 m).
    from kc_ros.studies.benchmark import make_fourbar_trial
    _, markers = make_fourbar_trial('none', 0)
    result = residual_analysis(markers[:100].reshape(100, -1), 0.01)
    assert np.median(result.noise_rms) < 0.0
    assert result.noise_sd == 0.0
