"""
The KCP projection of `kc_ros.core._kernels.kcp` without its per-iteration costs (numba).

The same equations in the same order of operations, so the same numbers: what differs is
how the work is done. The constraints are evaluated with 3-vectors held in registers
instead of small arrays, the Jacobian is read through its sparsity (each row touches a
few coordinates: `jacobian_pattern`), and the Cholesky factor is computed and applied by
its nonzeros (rows and columns of L found while factoring) rather than over its envelope.
Terms skipped are exact zeros (a product with a structural zero), which leave every sum
as it was while its terms are finite; a frame whose numbers are not finite anyway is
reported by the caller (`kc_ros.core.frame_kernels`) as one for the Python way.
"""

import math

import numpy as np
from numba import njit


def jacobian_pattern(n, dim, n_pts, pairs, angp):
    """(rowptr, cols): the coordinates each constraint row can touch, ascending (CSR)."""
    na = len(angp)
    rows = []
    for i, j in np.asarray(pairs).reshape(-1, 2):
        rows.append([p * dim + c for p in (int(i), int(j)) if p < n_pts for c in range(dim)])
    for k, pts in enumerate(np.asarray(angp).reshape(-1, 6)):
        rows.append([int(p) * dim + c for p in pts if p < n_pts for c in range(dim)]
                    + [n - na + k])
    rowptr = np.zeros(len(rows) + 1, np.int64)
    cols = []
    for r, row in enumerate(rows):
        row = sorted(set(row))
        cols += row
        rowptr[r + 1] = len(cols)
    return rowptr, np.array(cols, np.int64)


@njit(cache=True)
def _extended(q, const, dim, n_pts, rates):
    """
    The points of q (z = 0 in 2D), then the constant points (zero where ``rates``: the
    velocities of `_v`), as a (n_pts + n_const, 3) array: the loops read their points
    from it in line, without a helper call per point (a call that takes an array costs
    ~25 ns in its reference counts, many times the arithmetic).
    """
    X = np.empty((n_pts + const.shape[0], 3))
    for i in range(n_pts):
        X[i, 0] = q[i * dim]
        X[i, 1] = q[i * dim + 1]
        X[i, 2] = q[i * dim + 2] if dim == 3 else 0.0
    for k in range(const.shape[0]):
        for c in range(3):
            X[n_pts + k, c] = 0.0 if rates else const[k, c]
    return X


@njit(cache=True, inline='always')
def _sub(x, y):
    return x[0] - y[0], x[1] - y[1], x[2] - y[2]


@njit(cache=True, inline='always')
def _cross(x, y):
    return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])


@njit(cache=True, inline='always')
def _dot(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


@njit(cache=True, inline='always')
def _ga(rxu, a, r, u, S, nn, n2, ra, ua, cs, sn, c):
    """Component c of the angle equation's gradient in a (see `_kernels.evaluate`)."""
    gs = (rxu[c] - S / nn * a[c]) / nn
    gc = (-(ua * r[c] + ra * u[c]) + 2.0 * ra * ua / n2 * a[c]) / n2
    return gs * cs - gc * sn


@njit(cache=True)
def evaluate(q, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi, J, want_jac):
    """`_kernels.evaluate` (J zeroed on its pattern only: nothing else is ever written)."""
    nd = pairs.shape[0]
    na = angp.shape[0]
    n = q.size
    if want_jac:
        for r in range(nd + na):
            for e in range(rowptr[r], rowptr[r + 1]):
                J[r, cols[e]] = 0.0
    for k in range(nd):
        # the points and the gradient's entries read and written in line: a helper call
        # that takes an array costs ~25 ns (its reference counts), 20x the arithmetic
        a, b = pairs[k, 0], pairs[k, 1]
        if a < n_pts:
            x0, x1, x2 = q[a * dim], q[a * dim + 1], (q[a * dim + 2] if dim == 3 else 0.0)
        else:
            x0, x1, x2 = const[a - n_pts, 0], const[a - n_pts, 1], const[a - n_pts, 2]
        if b < n_pts:
            y0, y1, y2 = q[b * dim], q[b * dim + 1], (q[b * dim + 2] if dim == 3 else 0.0)
        else:
            y0, y1, y2 = const[b - n_pts, 0], const[b - n_pts, 1], const[b - n_pts, 2]
        d0, d1, d2 = x0 - y0, x1 - y1, x2 - y2
        phi[k] = d0 * d0 + d1 * d1 + d2 * d2 - L2[k]
        if want_jac:
            g0, g1, g2 = d0 * 2.0, d1 * 2.0, d2 * 2.0
            if a < n_pts:
                J[k, a * dim] += g0
                J[k, a * dim + 1] += g1
                if dim == 3:
                    J[k, a * dim + 2] += g2
            if b < n_pts:
                J[k, b * dim] += -g0
                J[k, b * dim + 1] += -g1
                if dim == 3:
                    J[k, b * dim + 2] += -g2
    X = _extended(q, const, dim, n_pts, False) if na else const
    for j in range(na):
        row = nd + j
        i0, i1, i2, i3, i4, i5 = angp[j, 0], angp[j, 1], angp[j, 2], angp[j, 3], angp[j, 4], \
            angp[j, 5]
        u = (X[i1, 0] - X[i0, 0], X[i1, 1] - X[i0, 1], X[i1, 2] - X[i0, 2])
        r = (X[i3, 0] - X[i2, 0], X[i3, 1] - X[i2, 1], X[i3, 2] - X[i2, 2])
        a = (X[i5, 0] - X[i4, 0], X[i5, 1] - X[i4, 1], X[i5, 2] - X[i4, 2])
        theta = q[n - na + j]
        cs = math.cos(theta)
        sn = math.sin(theta)
        n2 = _dot(a, a)
        nn = math.sqrt(n2)
        rxu = _cross(r, u)
        S = _dot(a, rxu) / nn
        ra = _dot(r, a)
        ua = _dot(u, a)
        C = _dot(r, u) - ra * ua / n2
        phi[row] = S * cs - C * sn
        if not want_jac:
            continue
        t = _cross(a, r)
        gu = (t[0] / nn * cs - (r[0] - ra / n2 * a[0]) * sn,
              t[1] / nn * cs - (r[1] - ra / n2 * a[1]) * sn,
              t[2] / nn * cs - (r[2] - ra / n2 * a[2]) * sn)
        t = _cross(u, a)
        gr = (t[0] / nn * cs - (u[0] - ua / n2 * a[0]) * sn,
              t[1] / nn * cs - (u[1] - ua / n2 * a[1]) * sn,
              t[2] / nn * cs - (u[2] - ua / n2 * a[2]) * sn)
        ga = (_ga(rxu, a, r, u, S, nn, n2, ra, ua, cs, sn, 0),
              _ga(rxu, a, r, u, S, nn, n2, ra, ua, cs, sn, 1),
              _ga(rxu, a, r, u, S, nn, n2, ra, ua, cs, sn, 2))
        # + at the head of each vector, - at its tail: (i1, i0) u, (i3, i2) r, (i5, i4) a
        grads = (gu, gu, gr, gr, ga, ga)
        ends = (i1, i0, i3, i2, i5, i4)
        for e in range(6):
            i = ends[e]
            if i < n_pts:
                g = grads[e]
                sign = 1.0 if e % 2 == 0 else -1.0
                J[row, i * dim] += sign * g[0]
                J[row, i * dim + 1] += sign * g[1]
                if dim == 3:
                    J[row, i * dim + 2] += sign * g[2]
        J[row, n - na + j] += -S * sn - C * cs


@njit(cache=True)
def angle_values(q, dim, n_pts, angp, const, out):
    """`_kernels.angle_values`."""
    X = _extended(q, const, dim, n_pts, False) if angp.shape[0] else const
    for j in range(angp.shape[0]):
        i0, i1, i2, i3, i4, i5 = angp[j, 0], angp[j, 1], angp[j, 2], angp[j, 3], angp[j, 4], \
            angp[j, 5]
        u = (X[i1, 0] - X[i0, 0], X[i1, 1] - X[i0, 1], X[i1, 2] - X[i0, 2])
        r = (X[i3, 0] - X[i2, 0], X[i3, 1] - X[i2, 1], X[i3, 2] - X[i2, 2])
        a = (X[i5, 0] - X[i4, 0], X[i5, 1] - X[i4, 1], X[i5, 2] - X[i4, 2])
        n2 = _dot(a, a)
        S = _dot(a, _cross(r, u)) / math.sqrt(n2)
        C = _dot(r, u) - _dot(r, a) * _dot(u, a) / n2
        out[j] = math.atan2(S, C)


@njit(cache=True)
def convective(q, qd, dim, n_pts, pairs, angp, const, out):
    """`_kernels.convective`."""
    nd = pairs.shape[0]
    na = angp.shape[0]
    n = q.size
    X = _extended(q, const, dim, n_pts, False)
    V = _extended(qd, const, dim, n_pts, True)
    for k in range(nd):
        i, j = pairs[k, 0], pairs[k, 1]
        dv = (V[i, 0] - V[j, 0], V[i, 1] - V[j, 1], V[i, 2] - V[j, 2])
        s = 0.0
        for c in range(3):
            s += dv[c] ** 2
        out[k] = 2.0 * s
    for j in range(na):
        i0, i1, i2, i3, i4, i5 = angp[j, 0], angp[j, 1], angp[j, 2], angp[j, 3], angp[j, 4], \
            angp[j, 5]
        u = (X[i1, 0] - X[i0, 0], X[i1, 1] - X[i0, 1], X[i1, 2] - X[i0, 2])
        u1 = (V[i1, 0] - V[i0, 0], V[i1, 1] - V[i0, 1], V[i1, 2] - V[i0, 2])
        r = (X[i3, 0] - X[i2, 0], X[i3, 1] - X[i2, 1], X[i3, 2] - X[i2, 2])
        r1 = (V[i3, 0] - V[i2, 0], V[i3, 1] - V[i2, 1], V[i3, 2] - V[i2, 2])
        a = (X[i5, 0] - X[i4, 0], X[i5, 1] - X[i4, 1], X[i5, 2] - X[i4, 2])
        a1 = (V[i5, 0] - V[i4, 0], V[i5, 1] - V[i4, 1], V[i5, 2] - V[i4, 2])
        theta = q[n - na + j]
        w = qd[n - na + j]
        t1 = _cross(r, u)
        P0 = _dot(a, t1)
        P1 = _dot(a1, t1)
        t1 = _cross(r1, u)
        P1 += _dot(a, t1)
        P2 = _dot(a1, t1)
        t1 = _cross(r, u1)
        P1 += _dot(a, t1)
        P2 += _dot(a1, t1)
        t1 = _cross(r1, u1)
        P2 = 2.0 * (P2 + _dot(a, t1))
        m0 = _dot(a, a)
        m1 = 2.0 * _dot(a, a1)
        m2 = 2.0 * _dot(a1, a1)
        n0 = math.sqrt(m0)
        n1 = 0.5 * m1 / n0
        n2 = (0.5 * m2 - n1 * n1) / n0
        S0 = P0 / n0
        S1 = (P1 - S0 * n1) / n0
        S2 = (P2 - 2.0 * S1 * n1 - S0 * n2) / n0
        D1 = _dot(r1, u) + _dot(r, u1)
        D2 = 2.0 * _dot(r1, u1)
        g0 = _dot(r, a)
        k0 = _dot(u, a)
        g1 = _dot(r1, a) + _dot(r, a1)
        k1 = _dot(u1, a) + _dot(u, a1)
        g2 = 2.0 * _dot(r1, a1)
        k2 = 2.0 * _dot(u1, a1)
        E0 = g0 * k0
        E1 = g1 * k0 + g0 * k1
        E2 = g2 * k0 + 2.0 * g1 * k1 + g0 * k2
        F0 = E0 / m0
        F1 = (E1 - F0 * m1) / m0
        F2 = (E2 - 2.0 * F1 * m1 - F0 * m2) / m0
        C0 = _dot(r, u) - F0
        C1 = D1 - F1
        C2 = D2 - F2
        cs = math.cos(theta)
        sn = math.sin(theta)
        c1 = -sn * w
        s1 = cs * w
        c2 = -cs * w * w
        s2 = -sn * w * w
        out[nd + j] = (S2 * cs + 2.0 * S1 * c1 + S0 * c2) - (C2 * sn + 2.0 * C1 * s1 + C0 * s2)
