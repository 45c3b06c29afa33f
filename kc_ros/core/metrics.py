"""
Scores of an estimate against the truth: the paper's eta, an effective lag, a text table.

Reference: "An Integrated Differentiation-Projection Approach for the Kinematic Data
Consistency of Biomechanical Systems", eq. (13), the normalised RMS residual, reported here in
percent as in its Table 1.
"""

import math

import numpy as np

# A column whose RMS is below this fraction of the overall RMS is "identically zero".
ZERO_SIGNAL_RATIO = 1e-12


def _as_pair(true, est):
    true = np.asarray(true, dtype=float)
    est = np.asarray(est, dtype=float)
    if true.shape != est.shape:
        raise ValueError(
            f'true and est must have the same shape, got {true.shape} and {est.shape}')
    if true.ndim == 0:
        raise ValueError('true and est must be arrays with at least one dimension, got scalars')
    return true, est


def eta(true, est, axis=0):
    """
    Return the normalised RMS residual of eq. (13), in percent, per column.

    ``eta = 100 * sqrt(sum (true - est)^2 / sum true^2)``, the sums running along ``axis``
    (time).

    Parameters
    ----------
    true : array_like, shape (n_frames, ...)
        True signal (time along ``axis``).
    est : array_like
        Estimate, same shape as ``true``.
    axis : int
        The time axis.

    Returns
    -------
    ndarray
        Percent; the shape of ``true`` without ``axis`` (0-d for a 1-D input). NaN (reported
        as 'n/a') for a column whose true signal is identically zero: its sum of squares is
        exactly zero, or its RMS is at most ``1e-12`` times the RMS of the whole of ``true``
        (round-off, such as the crank acceleration at constant speed).

    Raises
    ------
    ValueError
        If the shapes differ, the inputs are scalars, ``axis`` is out of range or there are
        no samples along it.

    """
    true, est = _as_pair(true, est)
    if not -true.ndim <= axis < true.ndim:
        raise ValueError(f'axis {axis} is out of range for arrays of shape {true.shape}')
    n_samples = true.shape[axis]
    if n_samples == 0:
        raise ValueError(f'no samples along axis {axis} (shape {true.shape})')
    residual = np.sum((true - est) ** 2, axis=axis)
    energy = np.sum(true ** 2, axis=axis)
    scale = np.sqrt(np.mean(true ** 2))
    zero = (energy == 0.0) | (energy <= n_samples * (ZERO_SIGNAL_RATIO * scale) ** 2)
    with np.errstate(divide='ignore', invalid='ignore'):
        result = 100.0 * np.sqrt(residual / energy)   # eq. (13)
    return np.asarray(np.where(zero, np.nan, result))


def effective_lag(t, true, est, max_lag):
    """
    Estimate the delay of ``est`` behind ``true``: the lag minimising RMS(est(t) - true(t - lag)).

    The mean square difference is evaluated at whole-sample lags 0, h, ..., max_lag over the
    overlapping samples, and the best one is refined by a parabola through it and its two
    neighbours (-h and max_lag + h included), the result clipped to [0, max_lag].

    Parameters
    ----------
    t : array_like, shape (n_frames,)
        Uniformly spaced sample times, seconds.
    true : array_like, shape (n_frames,) or (n_frames, n_columns)
        True signal.
    est : array_like
        Estimate, same shape as ``true``; finite.
    max_lag : float
        Largest lag searched, seconds, non-negative and below half the record.

    Returns
    -------
    float or ndarray, shape (n_columns,)
        Lag in seconds per column (a float for 1-D input).

    Raises
    ------
    ValueError
        On mismatched shapes, non-uniform or too short ``t``, non-finite data or a
        ``max_lag`` out of range.

    """
    true, est = _as_pair(true, est)
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.shape[0] != true.shape[0]:
        raise ValueError(
            f't must be 1-D with one time per sample ({true.shape[0]}), got shape {t.shape}')
    n = t.shape[0]
    if n < 3:
        raise ValueError(f'effective_lag needs at least 3 samples, got {n}')
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(true)) and np.all(np.isfinite(est))):
        raise ValueError('t, true and est must be finite')
    steps = np.diff(t)
    h = steps.mean()
    if h <= 0.0 or np.max(np.abs(steps - h)) > 1e-6 * h:
        raise ValueError('t must be uniformly spaced and increasing')
    if not np.isfinite(max_lag) or max_lag < 0.0:
        raise ValueError(f'max_lag must be non-negative and finite, got {max_lag!r}')
    k_max = int(math.floor(max_lag / h + 1e-9))
    if 2 * (k_max + 1) >= n:
        raise ValueError(
            f'max_lag {max_lag!r} s must be below half the record ({(n - 1) * h:g} s)')

    def mean_square(k):
        # est(t_i) against true(t_i - k h) = true[i - k]
        if k >= 0:
            diff = est[k:] - true[:n - k]
        else:
            diff = est[:n + k] - true[-k:]
        return np.mean(diff ** 2, axis=0)

    lags = np.arange(-1, k_max + 2)
    cost = np.stack([mean_square(int(k)) for k in lags])   # (k_max + 3, ...)
    best = 1 + np.argmin(cost[1:-1], axis=0)               # index into lags, lag in [0, k_max]
    c_minus = np.take_along_axis(cost, best[None] - 1, axis=0)[0]
    c_best = np.take_along_axis(cost, best[None], axis=0)[0]
    c_plus = np.take_along_axis(cost, best[None] + 1, axis=0)[0]
    curvature = c_minus - 2.0 * c_best + c_plus
    with np.errstate(divide='ignore', invalid='ignore'):
        offset = np.where(curvature > 0.0, 0.5 * (c_minus - c_plus) / curvature, 0.0)
    lag = np.clip((lags[best] + np.clip(offset, -1.0, 1.0)) * h, 0.0, max_lag)
    return float(lag) if lag.ndim == 0 else lag


def _format_value(value):
    if value is None:
        return 'n/a'
    value = float(value)
    return 'n/a' if math.isnan(value) else f'{value:.2f}'


def format_eta_table(rows, columns, label_header=''):
    """
    Format scores as a plain-text table, one row per label.

    Parameters
    ----------
    rows : sequence of (str, sequence of float)
        Row label and one value per column; NaN (or None) is printed as 'n/a'.
    columns : sequence of str
        Column headings.
    label_header : str
        Heading of the label column.

    Returns
    -------
    str
        Header, a rule, then the rows, values right-aligned with 2 decimals; lines joined by
        newlines, no trailing newline.

    Raises
    ------
    ValueError
        If a row does not have one value per column.

    """
    columns = [str(c) for c in columns]
    body = []
    for label, values in rows:
        values = list(values)
        if len(values) != len(columns):
            raise ValueError(
                f'row {label!r} has {len(values)} values for {len(columns)} columns')
        body.append((str(label), [_format_value(v) for v in values]))
    label_width = max([len(label_header)] + [len(label) for label, _ in body])
    widths = [max([len(c)] + [len(cells[j]) for _, cells in body])
              for j, c in enumerate(columns)]
    header = '  '.join([label_header.ljust(label_width)]
                       + [c.rjust(w) for c, w in zip(columns, widths)])
    lines = [header.rstrip(), '-' * len(header)]
    for label, cells in body:
        lines.append('  '.join([label.ljust(label_width)]
                               + [cell.rjust(w) for cell, w in zip(cells, widths)]))
    return '\n'.join(lines)
