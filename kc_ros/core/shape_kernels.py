"""
The rigid fit of `kc_ros.core.shape_match` compiled (numba): Kabsch's proper rotation.

The labeller fits each body's shape to its labelled points in every frame (its joint
centres, the check of its shape); a fit of a few points is microseconds of arithmetic
that NumPy's per-call costs (means, the SVD's wrapper, the determinant) made ~50 us.
"""

import math

import numpy as np
from numba import njit

_NONE = {2: np.zeros((0, 2)), 3: np.zeros((0, 3))}


def rigid_fit(shape, points, others=None):
    """
    The best proper rigid motion of ``shape`` onto ``points`` (rows matched).

    Returns the RMS distance (m) of the points from the moved shape, and ``others`` (rows
    in the shape's frame) moved with it (None without them).
    """
    shape = np.ascontiguousarray(shape, float)
    rest = _NONE[shape.shape[1]] if others is None else np.ascontiguousarray(others, float)
    rms, moved = rigid_fit_kernel(shape, np.ascontiguousarray(points, float), rest)
    return rms, None if others is None else moved


@njit(cache=True)
def rigid_fit_kernel(shape, points, others):
    """
    (rms, others moved): the best proper rigid motion of ``shape`` onto ``points``.

    ``shape`` and ``points`` (k, dim), rows matched; ``others`` (j, dim) in the shape's
    frame (j may be 0).
    """
    k, dim = shape.shape
    ca = np.zeros(dim)
    cb = np.zeros(dim)
    for i in range(k):
        for c in range(dim):
            ca[c] += shape[i, c]
            cb[c] += points[i, c]
    for c in range(dim):
        ca[c] /= k
        cb[c] /= k
    a = np.empty((k, dim))
    b = np.empty((k, dim))
    for i in range(k):
        for c in range(dim):
            a[i, c] = shape[i, c] - ca[c]
            b[i, c] = points[i, c] - cb[c]
    h = a.T @ b
    u, _, vt = np.linalg.svd(h)
    d = np.linalg.det(u @ vt)
    sign = 1.0 if d >= 0.0 else -1.0
    if d != d:
        sign = 1.0
    for i in range(dim):
        u[i, dim - 1] *= sign
    r = u @ vt                # rotation taking a's rows onto b's: a @ r ~ b
    s = 0.0
    for i in range(k):
        for c in range(dim):
            e = -b[i, c]
            for j in range(dim):
                e += a[i, j] * r[j, c]
            s += e * e
    rms = math.sqrt(s / k)
    moved = np.empty((others.shape[0], dim))
    for i in range(others.shape[0]):
        for c in range(dim):
            x = cb[c]
            for j in range(dim):
                x += (others[i, j] - ca[j]) * r[j, c]
            moved[i, c] = x
    return rms, moved


def rigid_fit_reference(shape, points, others=None):
    """
    `rigid_fit` in NumPy, the reference of the tests (the same returns).
    """
    ca, cb = shape.mean(axis=0), points.mean(axis=0)
    a, b = shape - ca, points - cb
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    fix = np.ones(a.shape[1])
    fix[-1] = d
    r = (u * fix) @ vt        # rotation taking a's rows onto b's: a @ r ~ b
    rms = float(np.sqrt(((a @ r - b) ** 2).sum(axis=1).mean()))
    moved = None if others is None else (np.asarray(others) - ca) @ r + cb
    return rms, moved
