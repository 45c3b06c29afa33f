"""
Data-driven low-pass cut-off (Winter's residual analysis) and a zero-lag Butterworth filter.

Reference: D. A. Winter, Biomechanics and Motor Control of Human Movement, 4th ed., Wiley
2009, sec. 3.4.4 (digital filtering, the cut-off correction of a filter run twice, and the
residual analysis of sec. 3.4.4.3).

The zero-lag filter runs a Butterworth low-pass of order n forward and backward
(`scipy.signal.sosfiltfilt`), so its magnitude is |H|^2 and its phase zero. For the -3 dB point
of the double pass to land on the requested cut-off fc, the single pass is designed at a higher
frequency. In the pre-warped (bilinear) domain the Butterworth is
|H|^2 = 1 / (1 + (W / Wd)^(2n)) with W = tan(pi f h); |H(fc)|^4 = 1/2 gives

    Wd = tan(pi fc h) / C,    C = (sqrt(2) - 1)^(1 / (2n))

(C = 0.802 for n = 2, Winter's "4th-order zero-lag"), and the single pass is designed at
fd = atan(Wd) / (pi h), which `scipy.signal.butter(..., fs=1/h)` pre-warps back to Wd. The
design is thus exact for the digital filter, not only at low fc h.

Residual analysis: R(f) is the RMS difference between the raw and the filtered signal for
cut-offs f on a grid. Above the signal's band R(f) is noise that the filter lets through
less and less as f rises, nearly a straight line in f; its intercept a at f = 0 estimates
the noise RMS, and the cut-off is where R(f) falls to a (the signal distortion then equals
the noise that passes, in Winter's argument). The line is fitted by least squares on the
upper half of the grid, f >= `FIT_FROM` * max(grid), a fixed, reproducible choice instead of
Winter's visual pick of where the curve becomes straight; the default grid reaches 0.45 times
the sampling rate, so that half lies in 0.225-0.45 fs, well into the noise for
biomechanical data sampled at 50 Hz or more. For white noise of SD sigma the expected
residual curve of the order-2 filter on the default grid gives an intercept of 1.02 sigma:
`ResidualAnalysis.noise_rms` is then the noise SD itself to within about 2 %.
"""

from dataclasses import dataclass
import math

import numpy as np
from scipy import signal

# The line through the noise part of R(f) is fitted on f >= FIT_FROM * max(frequencies).
FIT_FROM = 0.5
# Default grid of residual analysis, in units of the sampling rate: 0.005 fs, 0.010 fs, ...,
# 0.45 fs (90 cut-offs; 0.5 Hz to 45 Hz at 100 Hz).
GRID_STEP = 0.005
GRID_TOP = 0.45
# Columns with fewer finite samples than this are skipped by residual analysis.
MIN_SAMPLES = 20
# A column whose peak-to-peak range is at most this fraction of its largest magnitude is
# constant (round-off aside) and skipped by residual analysis.
CONSTANT_RATIO = 1e-9
MIN_FRAMES = 3


def _check_step(h):
    if isinstance(h, bool) or not isinstance(h, (int, float, np.integer, np.floating)) \
            or not math.isfinite(h) or h <= 0:
        raise ValueError(f'h (sample interval, s) must be a finite number > 0, got {h!r}')
    return float(h)


def _check_order(order):
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f'order (of the single pass) must be an integer >= 1, got {order!r}')
    return int(order)


def _check_cutoff(cutoff_hz, h, name='cutoff_hz'):
    if isinstance(cutoff_hz, bool) \
            or not isinstance(cutoff_hz, (int, float, np.integer, np.floating)) \
            or not math.isfinite(cutoff_hz) or cutoff_hz <= 0:
        raise ValueError(f'{name} must be a finite number > 0 (Hz), got {cutoff_hz!r}')
    nyquist = 0.5 / h
    if cutoff_hz >= nyquist:
        raise ValueError(f'{name} {cutoff_hz:g} Hz must be below the Nyquist frequency '
                         f'{nyquist:g} Hz (h = {h:g} s)')
    return float(cutoff_hz)


def _check_signal(X):
    X = np.asarray(X, dtype=float)
    if X.ndim not in (1, 2):
        raise ValueError(f'X must have shape (n_frames,) or (n_frames, n_columns), '
                         f'got shape {X.shape}')
    if X.shape[0] < MIN_FRAMES:
        raise ValueError(f'X must have at least {MIN_FRAMES} frames, got {X.shape[0]} '
                         f'(shape {X.shape})')
    if X.ndim == 2 and X.shape[1] == 0:
        raise ValueError(f'X has no columns (shape {X.shape})')
    return X


def design_frequency(cutoff_hz, h, order=2):
    """
    Return the single-pass design frequency whose double pass has its -3 dB point at the cut-off.

    fd = atan(tan(pi fc h) / C) / (pi h) with C = (sqrt(2) - 1)^(1 / (2 order)) (module
    docstring); always below the Nyquist frequency.

    Parameters
    ----------
    cutoff_hz : float
        -3 dB frequency of the forward-backward filter, Hz, below the Nyquist frequency.
    h : float
        Sample interval, seconds.
    order : int
        Order of the single pass.

    Returns
    -------
    float
        Hz, to give `scipy.signal.butter` with ``fs = 1 / h``.

    """
    h = _check_step(h)
    order = _check_order(order)
    cutoff_hz = _check_cutoff(cutoff_hz, h)
    correction = (math.sqrt(2.0) - 1.0) ** (1.0 / (2 * order))   # C, 0.802 for order 2
    warped = math.tan(math.pi * cutoff_hz * h) / correction     # Wd = tan(pi fc h) / C
    return math.atan(warped) / (math.pi * h)


def _zero_lag(X, h, cutoff_hz, order):
    """Filter finite, validated columns along axis 0 (no checks)."""
    sos = signal.butter(order, design_frequency(cutoff_hz, h, order), btype='low',
                        fs=1.0 / h, output='sos')
    # sosfiltfilt's own default pad length, clamped so that short records are accepted.
    n_zero = min(np.sum(sos[:, 2] == 0), np.sum(sos[:, 5] == 0))
    padlen = min(3 * (2 * len(sos) + 1 - n_zero), X.shape[0] - 1)
    return signal.sosfiltfilt(sos, X, axis=0, padtype='odd', padlen=padlen)


def butter_zero_lag(X, h, cutoff_hz, order=2):
    """
    Low-pass each column with a zero-lag (forward-backward) Butterworth filter.

    The single pass of order ``order`` is designed so that the double pass is -3 dB at
    ``cutoff_hz`` (module docstring); order 2 is the biomechanics "4th-order zero-lag"
    filter. The ends are padded by odd reflection (`scipy.signal.sosfiltfilt`, padtype
    'odd') over ``3 (2 n_sections + 1)`` samples, 9 for order 2, or ``n_frames - 1`` if
    the record is shorter.

    Parameters
    ----------
    X : array_like, shape (n_frames,) or (n_frames, n_columns)
        Uniformly sampled signal, time along axis 0, at least 3 frames, finite (fill gaps
        first).
    h : float
        Sample interval, seconds.
    cutoff_hz : float
        -3 dB frequency of the double pass, Hz, > 0 and below the Nyquist frequency 1/(2h).
    order : int
        Order of the single pass (>= 1).

    Returns
    -------
    ndarray
        Filtered signal, the shape of ``X``.

    Raises
    ------
    ValueError
        If ``h``, ``cutoff_hz`` or ``order`` is invalid, the cut-off is not below the
        Nyquist frequency, ``X`` has the wrong shape or too few frames, or a column holds
        NaN or infinity (the message names the columns).

    """
    h = _check_step(h)
    order = _check_order(order)
    cutoff_hz = _check_cutoff(cutoff_hz, h)
    X = _check_signal(X)
    bad = ~np.isfinite(X)
    if bad.any():
        if X.ndim == 1:
            raise ValueError(f'X contains NaN or infinity ({int(bad.sum())} samples); '
                             f'fill the gaps first')
        columns = np.flatnonzero(bad.any(axis=0)).tolist()
        raise ValueError(f'X column(s) {columns} contain NaN or infinity; fill the gaps first')
    return _zero_lag(X, h, cutoff_hz, order)


def zero_lag_derivatives(X, h, cutoff_hz, order=2):
    """
    Zero-lag filter a signal and differentiate it twice.

    V is the central difference of the filtered signal, ``np.gradient(Xf, h, edge_order=2)``
    ((x[i+1] - x[i-1]) / 2h inside, second-order one-sided differences at the two ends), and
    A the same operator applied to V, which inside is (x[i+2] - 2 x[i] + x[i-2]) / (4 h^2).
    Both are second-order accurate; the relative error on a sinusoid of frequency f is about
    (2 pi f h)^2 / 6 for V and four times that for A (0.07 % and 0.3 % at f h = 0.01).

    Parameters
    ----------
    X : array_like, shape (n_frames,) or (n_frames, n_columns)
        Uniformly sampled signal, finite, at least 3 frames.
    h : float
        Sample interval, seconds.
    cutoff_hz : float
        -3 dB frequency of the zero-lag filter, Hz (see `butter_zero_lag`).
    order : int
        Order of the single pass.

    Returns
    -------
    Xf, V, A : ndarray
        Filtered signal, its first and second time derivatives (units of X per second and per
        second squared), each the shape of ``X``.

    Raises
    ------
    ValueError
        As `butter_zero_lag`.

    """
    Xf = butter_zero_lag(X, h, cutoff_hz, order)
    h = float(h)
    V = np.gradient(Xf, h, axis=0, edge_order=2)
    A = np.gradient(V, h, axis=0, edge_order=2)
    return Xf, V, A


@dataclass(frozen=True, eq=False)
class ResidualAnalysis:
    """
    Result of Winter's residual analysis.

    Attributes
    ----------
    frequencies : ndarray, shape (n_freq,)
        Cut-off grid, Hz.
    residuals : ndarray, shape (n_freq, n_columns)
        RMS of raw minus zero-lag filtered signal per cut-off and column (units of X); NaN
        for skipped columns.
    noise_rms : ndarray, shape (n_columns,)
        Intercept at 0 Hz of the line fitted to the upper half of the residual curve: the
        estimate of the noise RMS (for white noise, the noise SD within about 2 %); NaN for
        skipped columns.
    cutoffs_hz : ndarray, shape (n_columns,)
        Per column, the lowest frequency at which the residual falls to ``noise_rms``,
        interpolated linearly between grid points (the lowest grid frequency if the residual
        is already below it there, the highest if it never gets there); NaN for skipped
        columns.
    cutoff_hz : float
        One cut-off for all columns: the median of ``cutoffs_hz`` over the columns analysed.
    noise_sd : float
        The median of ``noise_rms`` over the columns analysed: for white noise an estimate
        of its SD (see ``noise_rms``); 0 where that median is negative (the line's
        intercept below zero: no noise detectable above the signal's own residual).
    skipped : tuple of (int, str)
        Column index and reason (``'constant'``, ``'too_few_samples'``) of every column
        left out.

    """

    frequencies: np.ndarray
    residuals: np.ndarray
    noise_rms: np.ndarray
    cutoffs_hz: np.ndarray
    cutoff_hz: float
    noise_sd: float
    skipped: tuple = ()


def default_frequencies(h):
    """
    Return the default cut-off grid of `residual_analysis`.

    0.005, 0.010, ..., 0.45 times the sampling rate 1/h (90 frequencies, Hz).
    """
    h = _check_step(h)
    return (GRID_STEP / h) * np.arange(1, int(round(GRID_TOP / GRID_STEP)) + 1)


def _check_frequencies(frequencies, h):
    f = np.asarray(frequencies, dtype=float)
    if f.ndim != 1 or f.shape[0] < 4:
        raise ValueError(f'frequencies must be a 1-D grid of at least 4 cut-offs, got shape '
                         f'{f.shape}')
    if not np.all(np.isfinite(f)) or f[0] <= 0 or np.any(np.diff(f) <= 0):
        raise ValueError(f'frequencies must be finite, > 0 and strictly increasing, got {f}')
    nyquist = 0.5 / h
    if f[-1] >= nyquist:
        raise ValueError(f'frequencies must be below the Nyquist frequency {nyquist:g} Hz '
                         f'(h = {h:g} s), got a highest cut-off of {f[-1]:g} Hz')
    n_fit = int(np.sum(f >= FIT_FROM * f[-1]))
    if n_fit < 3:
        raise ValueError(f'frequencies must have at least 3 cut-offs in the upper half of the '
                         f'grid ({FIT_FROM * f[-1]:g}-{f[-1]:g} Hz) for the line fit, '
                         f'got {n_fit}')
    return f


def _filled(x):
    """Trim leading and trailing NaN and interpolate interior gaps linearly; None if < 20."""
    finite = np.isfinite(x)
    if np.sum(finite) < MIN_SAMPLES:
        return None
    index = np.flatnonzero(finite)
    lo, hi = index[0], index[-1] + 1
    x = x[lo:hi].copy()
    gaps = ~finite[lo:hi]
    if gaps.any():
        k = np.arange(len(x))
        x[gaps] = np.interp(k[gaps], k[~gaps], x[~gaps])
    return x


def _cutoff(frequencies, residual, level):
    """Lowest frequency where the residual curve falls to ``level``, linearly interpolated."""
    below = np.flatnonzero(residual <= level)
    if below.size == 0:
        return float(frequencies[-1])
    i = below[0]
    if i == 0:
        return float(frequencies[0])
    f0, f1, r0, r1 = frequencies[i - 1], frequencies[i], residual[i - 1], residual[i]
    return float(f0 + (f1 - f0) * (r0 - level) / (r0 - r1))


def residual_analysis(X, h, frequencies=None, order=2):
    """
    Choose a low-pass cut-off per column by Winter's residual analysis.

    For each column the RMS residual R(f) between the raw and the zero-lag filtered signal
    (`butter_zero_lag`) is computed over the grid; a least-squares line is fitted to R(f) on
    f >= 0.5 max(frequencies) (the noise-dominated part, module docstring); its intercept at
    0 Hz is the noise RMS a, and the column's cut-off is the lowest frequency with R(f) <= a.

    Gaps: leading and trailing NaN of a column are trimmed and interior NaN filled by linear
    interpolation before the column is analysed (filled samples carry no noise, so long gaps
    lower the noise estimate somewhat). Columns with fewer than 20 finite samples, and
    constant ones (peak-to-peak range at most 1e-9 of their largest magnitude), are skipped:
    NaN in the per-column results.

    Parameters
    ----------
    X : array_like, shape (n_frames,) or (n_frames, n_columns)
        Uniformly sampled raw signal, time along axis 0; NaN marks missing samples.
    h : float
        Sample interval, seconds.
    frequencies : array_like, shape (n_freq,), optional
        Cut-off grid, Hz: strictly increasing, > 0, below the Nyquist frequency, with at
        least 3 points in its upper half; it should reach well into the noise (near the
        Nyquist frequency). Default `default_frequencies`: 0.005 to 0.45 times the sampling
        rate in steps of 0.005 (0.5 to 45 Hz at 100 Hz).
    order : int
        Order of the single pass of the zero-lag filter.

    Returns
    -------
    ResidualAnalysis
        Per-column results (one column for 1-D input) and the medians over the columns
        analysed.

    Raises
    ------
    ValueError
        If ``h``, ``order`` or ``frequencies`` is invalid, ``X`` has the wrong shape, or no
        column can be analysed (all constant, all NaN or too short).

    """
    h = _check_step(h)
    order = _check_order(order)
    X = _check_signal(X)
    f = default_frequencies(h) if frequencies is None else _check_frequencies(frequencies, h)
    columns = X.reshape(X.shape[0], -1)
    n_columns = columns.shape[1]
    residuals = np.full((f.shape[0], n_columns), np.nan)
    noise = np.full(n_columns, np.nan)
    cutoffs = np.full(n_columns, np.nan)
    skipped = []
    # Columns of the same length after trimming are filtered together, as one block.
    groups = {}
    for j in range(n_columns):
        x = _filled(columns[:, j])
        if x is None:
            skipped.append((j, 'too_few_samples'))
            continue
        scale = np.max(np.abs(x))
        if np.ptp(x) <= CONSTANT_RATIO * scale:
            skipped.append((j, 'constant'))
            continue
        groups.setdefault(len(x), []).append((j, x))
    if not groups:
        raise ValueError(f'no column of X (shape {X.shape}) can be analysed: every one is '
                         f'constant or has fewer than {MIN_SAMPLES} finite samples '
                         f'(skipped: {skipped})')
    for members in groups.values():
        index = [j for j, _ in members]
        block = np.column_stack([x for _, x in members])
        for i, cutoff in enumerate(f):
            diff = block - _zero_lag(block, h, cutoff, order)
            residuals[i, index] = np.sqrt(np.mean(diff ** 2, axis=0))   # R(f)
    fit = f >= FIT_FROM * f[-1]
    used = np.array(sorted(j for members in groups.values() for j, _ in members))
    slope_intercept = np.polyfit(f[fit], residuals[fit][:, used], 1)   # R ~ b f + a
    noise[used] = slope_intercept[1]
    for j in used:
        cutoffs[j] = _cutoff(f, residuals[:, j], noise[j])
    return ResidualAnalysis(frequencies=f, residuals=residuals, noise_rms=noise,
                            cutoffs_hz=cutoffs, cutoff_hz=float(np.median(cutoffs[used])),
                            noise_sd=max(0.0, float(np.median(noise[used]))),
                            skipped=tuple(sorted(skipped)))
