"""
The inner loops of `kc_ros.core.shape_match` compiled (numba).

* `rigid_fit`: Kabsch's proper rotation of a body's shape onto its labelled points. The
  labeller fits each body in every frame (its joint centres, the check of its shape); a
  fit of a few points is microseconds of arithmetic that NumPy's per-call costs (means,
  the SVD's wrapper, the determinant) made ~20-50 us. Its NumPy form,
  `rigid_fit_reference`, is the tests' reference (they agree to round-off).
* `candidates`: the points a marker may take at a node of the interpretation tree, with
  NumPy's arithmetic in its order (the same bits: the search's choices do not change).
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


@njit(cache=True, inline='always')
def _row_sum(a, n):
    """sum(a[:n]) in the order of NumPy's pairwise summation (rows of up to 128 terms)."""
    if n < 8:
        s = 0.0
        for k in range(n):
            s += a[k]
        return s
    r = np.empty(8)
    for k in range(8):
        r[k] = a[k]
    k = 8
    while k + 8 <= n:
        for j in range(8):
            r[j] += a[k + j]
        k += 8
    s = (r[0] + r[1]) + (r[2] + r[3]) + ((r[4] + r[5]) + (r[6] + r[7]))
    while k < n:
        s += a[k]
        k += 1
    return s


@njit(cache=True)
def candidates(cloud, free, allowed, use_allowed, ends, others, lengths, tols, order,
               use_order):
    """
    The points a marker may take in the tree search (`shape_match._Search.run`), best
    first: (points, their squared distance errors, distances checked).

    A free point (and ``allowed``, if ``use_allowed``) within ``tols`` of every distance
    ``lengths`` to the placed ends ``ends[others]`` (NaN rows: not placed); ranked by
    ``order`` plus the error (``use_order``), else the error, ties in point order.
    The arithmetic of the NumPy expressions it replaces, in their order.
    """
    k, dim = cloud.shape
    m = others.shape[0]
    ok = np.zeros(m, np.bool_)
    n_ok = 0
    for j in range(m):
        fin = True
        for c in range(dim):
            v = ends[others[j], c]
            if not (v - v == 0.0):
                fin = False
        ok[j] = fin
        n_ok += fin
    idx = np.empty(k, np.int64)
    err = np.empty(k)
    e = np.empty(m)
    n = 0
    for u in range(k):
        if not free[u] or (use_allowed and not allowed[u]):
            continue
        good = True
        q = 0
        for j in range(m):
            if not ok[j]:
                continue
            s = 0.0
            for c in range(dim):
                d = cloud[u, c] - ends[others[j], c]
                s += d * d
            x = abs(math.sqrt(s) - lengths[j])
            if not x <= tols[j]:
                good = False
                break
            e[q] = x * x
            q += 1
        if not good:
            continue
        idx[n] = u
        err[n] = _row_sum(e, q) if n_ok else 0.0
        n += 1
    idx, err = idx[:n], err[:n]
    rank = err.copy()
    if use_order:
        for r in range(n):
            rank[r] = order[idx[r]] + err[r]
    sort = np.argsort(rank, kind='mergesort')
    return idx[sort], err[sort], n_ok


def warm_up():
    """Load (or compile) the kernels of this module on tiny inputs."""
    shape = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    rigid_fit(shape, shape + 0.5, shape[:1])
    rigid_fit(shape, shape)
    free = np.ones(3, bool)
    candidates(shape, free, free, True, shape, np.array([0, 1]), np.ones(2), np.ones(2),
               np.zeros(3), True)
