"""
Three-point central differences on uneven grids: the raw derivatives of the paper's Fig. 2a.
"""

import numpy as np


def _derivative_weights(x0, nodes, order):
    """Return w with sum_k w_k f(nodes_k) = f^(order)(x0) for polynomials of degree < n."""
    scale = nodes[1] - nodes[0]
    s = (nodes - x0) / scale
    n = len(nodes)
    powers = np.arange(n)
    vander = s[None, :] ** powers[:, None]      # row j: s_k^j
    rhs = np.zeros(n)
    rhs[order] = float(np.prod(np.arange(1, order + 1)))   # d^m/ds^m s^j at 0 = m! delta_jm
    return np.linalg.solve(vander, rhs) / scale ** order


def central_differences(t, y):
    """
    Differentiate by three-point central differences, as in the paper's Fig. 2a.

    Interior points use the nonuniform three-point formulas (second order for uniform steps,
    exact for quadratics on any grid); the ends use one-sided second-order formulas: three
    points for the first derivative, four for the second.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times, seconds, strictly increasing, n >= 4; steps may be uneven.
    y : array_like, shape (n, ...)
        Samples, time along axis 0.

    Returns
    -------
    yd, ydd : ndarray, shape of ``y``
        First and second derivatives.

    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1:
        raise ValueError(f't must be one-dimensional, got shape {t.shape}')
    if t.shape[0] < 4:
        raise ValueError(f'central_differences needs at least 4 samples, got {t.shape[0]}')
    if y.ndim == 0 or y.shape[0] != t.shape[0]:
        raise ValueError(f'y must have {t.shape[0]} samples along axis 0, got shape {y.shape}')
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0.0):
        raise ValueError('t must be finite and strictly increasing')
    step = np.diff(t).reshape((-1,) + (1,) * (y.ndim - 1))
    h1, h2 = step[:-1], step[1:]
    ym, y0, yp = y[:-2], y[1:-1], y[2:]
    yd = np.empty_like(y)
    ydd = np.empty_like(y)
    yd[1:-1] = (-h2 / (h1 * (h1 + h2)) * ym + (h2 - h1) / (h1 * h2) * y0
                + h1 / (h2 * (h1 + h2)) * yp)
    ydd[1:-1] = 2.0 * (ym / (h1 * (h1 + h2)) - y0 / (h1 * h2) + yp / (h2 * (h1 + h2)))
    ends = ((0, slice(0, 3), slice(0, 4)), (-1, slice(-3, None), slice(-4, None)))
    for end, nodes1, nodes2 in ends:
        w1 = _derivative_weights(t[end], t[nodes1], 1)
        w2 = _derivative_weights(t[end], t[nodes2], 2)
        yd[end] = np.tensordot(w1, y[nodes1], axes=(0, 0))
        ydd[end] = np.tensordot(w2, y[nodes2], axes=(0, 0))
    return yd, ydd
