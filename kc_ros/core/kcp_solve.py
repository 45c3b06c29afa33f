"""
`kcp_fast`: one KCP frame as `kc_ros.core._kernels.kcp` computes it, by the nonzeros.

See `kc_ros.core.kcp_kernel` for what differs (the work, not the numbers). The matrices
live in a workspace made once per run of frames (`workspace`).
"""

import math

import numpy as np
from numba import njit

from kc_ros.core._kernels import _add_distance_hessian as _hessian, _merit
from kc_ros.core.kcp_kernel import angle_values, convective, evaluate, jacobian_pattern


def workspace(n, rowptr, cols):
    """
    The work arrays of `kcp_fast` for n coordinates and the Jacobian pattern (rowptr, cols).

    (M, L, J, Jfull, row nonzeros of L, their counts, column nonzeros, their counts,
    an index buffer, the lower pattern of M as (mptr, mcols), an accumulator, the values of
    L by column in the order of the column nonzeros, the place of each row nonzero in its
    column's list). The nonzeros of L are its structure, found once here from the pattern
    of M (`_symbolic`): every entry that can be nonzero, ascending; an entry that comes out
    an exact zero in a frame is kept (its products are zeros).
    """
    m = len(rowptr) - 1
    B = np.zeros((m, n))
    rows = np.repeat(np.arange(m), np.diff(rowptr))
    B[rows, cols] = 1.0
    P = np.tril(B.T @ B > 0.0) | np.eye(n, dtype=bool)    # M's lower pattern
    counts = P.sum(axis=1)
    mptr = np.zeros(n + 1, np.int64)
    mptr[1:] = np.cumsum(counts)
    mcols = np.nonzero(P)[1].astype(np.int64)             # row by row, ascending
    rnz, rcnt, cnz, ccnt, rpos = _symbolic(n, mptr, mcols)
    return (np.zeros((n, n)), np.zeros((n, n)), np.zeros((m, n)), np.zeros((m, n)),
            rnz, rcnt, cnz, ccnt, np.zeros(n, np.int64), mptr, mcols, np.zeros(n),
            np.zeros((n, n)), rpos)


@njit(cache=True)
def _symbolic(n, mptr, mcols):
    """
    The structure of the Cholesky factor of a matrix of lower pattern (mptr, mcols): each
    row's nonzeros (its reach in the elimination tree), ascending, the rows of each column,
    ascending, and the place of each row nonzero in its column's list.
    """
    rnz, rcnt = np.zeros((n, n), np.int64), np.zeros(n, np.int64)
    cnz, ccnt = np.zeros((n, n), np.int64), np.zeros(n, np.int64)
    rpos = np.zeros((n, n), np.int64)
    parent = np.full(n, -1, np.int64)
    mark = np.full(n, -1, np.int64)
    reach = np.zeros(n, np.bool_)
    for i in range(n):
        mark[i] = i
        for e in range(mptr[i], mptr[i + 1]):
            j = mcols[e]
            while j >= 0 and mark[j] != i:
                mark[j] = i
                reach[j] = True
                if parent[j] < 0:
                    parent[j] = i
                j = parent[j]
        for j in range(i):       # ascending
            if reach[j]:
                reach[j] = False
                rnz[i, rcnt[i]] = j
                rpos[i, rcnt[i]] = ccnt[j]
                rcnt[i] += 1
                cnz[j, ccnt[j]] = i
                ccnt[j] += 1
    return rnz, rcnt, cnz, ccnt, rpos


@njit(cache=True)
def _normal(J, rowptr, cols, w_eff, alpha, M, ws):
    """
    `_kernels._normal_matrix`, its lower triangle (all `_chol` reads): the nonzeros of
    each row found on its pattern, M cleared on its pattern only.
    """
    idx, mptr, mcols = ws[8], ws[9], ws[10]
    n = M.shape[0]
    for i in range(n):
        for e in range(mptr[i], mptr[i + 1]):
            M[i, mcols[e]] = 0.0
    for r in range(rowptr.size - 1):
        nnz = 0
        for e in range(rowptr[r], rowptr[r + 1]):
            j = cols[e]
            if J[r, j] != 0.0:
                idx[nnz] = j
                nnz += 1
        for a in range(nnz):
            ja = idx[a]
            ga = alpha * J[r, ja]
            for b in range(a + 1):
                jb = idx[b]
                M[ja, jb] += ga * J[r, jb]
    for i in range(n):
        M[i, i] += w_eff[i]


@njit(cache=True)
def _chol(M, ws):
    """
    `_kernels._cholesky` by the structure of L; False where M is not positive definite.

    Row i of L solves L[:i, :i] y = M[i, :i] column by column: each y_j found updates the
    rows below it that column j of L reaches, in ascending j, which subtracts the same
    products in the same order as the row-by-row dot products of `_kernels._cholesky`
    (the products with entries outside the structure, zeros, left out; those with its
    entries that are zero in this frame subtract exact zeros).
    """
    L, rnz, rcnt, cnz, x, Lc, rpos = ws[1], ws[4], ws[5], ws[6], ws[11], ws[12], ws[13]
    n = M.shape[0]
    for i in range(n):
        cnt = rcnt[i]
        for e in range(cnt):
            j = rnz[i, e]
            x[j] = M[i, j]
        for e in range(cnt):
            j = rnz[i, e]
            v = x[j] / L[j, j]
            L[i, j] = v
            here = rpos[i, e]          # column j's rows above i come first in its list
            Lc[j, here] = v
            for f in range(here):
                x[cnz[j, f]] -= Lc[j, f] * v
        s = M[i, i]
        for e in range(cnt):
            k = rnz[i, e]
            s -= L[i, k] * L[i, k]
        if s <= 0.0:
            return False
        L[i, i] = math.sqrt(s)
    return True


@njit(cache=True)
def _solve(ws, b, x):
    """`_kernels._chol_solve` by the nonzeros of L."""
    L, rnz, rcnt, cnz, ccnt, Lc = ws[1], ws[4], ws[5], ws[6], ws[7], ws[12]
    n = b.size
    for i in range(n):
        s = b[i]
        for e in range(rcnt[i]):
            k = rnz[i, e]
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for e in range(ccnt[i]):
            s -= Lc[i, e] * x[cnz[i, e]]
        x[i] = s / L[i, i]


@njit(cache=True)
def _jx(J, rowptr, cols, x, out):
    for r in range(rowptr.size - 1):
        s = 0.0
        for e in range(rowptr[r], rowptr[r + 1]):
            s += J[r, cols[e]] * x[cols[e]]
        out[r] = s


@njit(cache=True)
def _jtx(J, rowptr, cols, y, out):
    out[:] = 0.0
    for r in range(rowptr.size - 1):
        yr = y[r]
        if yr != 0.0:
            for e in range(rowptr[r], rowptr[r + 1]):
                out[cols[e]] += J[r, cols[e]] * yr


@njit(cache=True)
def _refined(ws, J, rowptr, cols, w, x_star, c, alpha, refinements, x):
    """`_kernels._refined`."""
    m = J.shape[0]
    n = x.size
    sigma = np.zeros(m)
    t = np.empty(m)
    u = np.empty(m)
    g = np.empty(n)
    dx = np.empty(n)
    x[:] = x_star
    for _ in range(refinements + 1):
        _jx(J, rowptr, cols, x, t)
        for r in range(m):
            u[r] = sigma[r] + alpha * (t[r] + c[r])
        _jtx(J, rowptr, cols, u, g)
        for i in range(n):
            g[i] = w[i] * (x[i] - x_star[i]) + g[i]
        _solve(ws, g, dx)
        for i in range(n):
            x[i] -= dx[i]
        _jx(J, rowptr, cols, x, t)
        for r in range(m):
            sigma[r] += alpha * (t[r] + c[r])


@njit(cache=True)
def _mask(phi, J, rowptr, cols, nd, dep, jac):
    for j in range(dep.size):
        if dep[j]:
            phi[nd + j] = 0.0
            if jac:
                for e in range(rowptr[nd + j], rowptr[nd + j + 1]):
                    J[nd + j, cols[e]] = 0.0


@njit(cache=True)
def _set_dependent(q, dim, n_pts, angp, const, dep, buf):
    na = dep.size
    n = q.size
    angle_values(q, dim, n_pts, angp, const, buf)
    for j in range(na):
        if dep[j]:
            th = q[n - na + j]
            d = buf[j] - th
            d = (d + math.pi) % (2.0 * math.pi) - math.pi
            q[n - na + j] = th + d


@njit(cache=True)
def _rates(J, rowptr, cols, x, c, nd, dep, n):
    """`_kernels._dependent_rates`."""
    na = dep.size
    for j in range(na):
        if dep[j]:
            row = nd + j
            col = n - na + j
            s = c[row]
            for e in range(rowptr[row], rowptr[row + 1]):
                i = cols[e]
                if i != col:
                    s += J[row, i] * x[i]
            x[col] = -s / J[row, col]


@njit(cache=True)
def _max_abs(x):
    """np.max(np.abs(x)) (NaN if any), 0 for none."""
    out = 0.0
    for v in x:
        a = abs(v)
        if a != a:
            return a
        if a > out:
            out = a
    return out


@njit(cache=True)
def kcp_fast(q_star, qd_star, qdd_star, w, q_start, alpha, dq_tol, phi_tol, max_iterations,
             refinements, eps_weight, dim, n_pts, pairs, L2, angp, const, rowptr, cols, ws,
             q, qd, qdd, lam):
    """
    `_kernels.kcp` into q, qd, qdd and lam (in: the start multipliers, out: the last).

    Returns (ok, residual, velocity residual, acceleration residual, iterations,
    converged); not ok where `_kernels.kcp` raises (a matrix not positive definite).
    """
    n = q_star.size
    nd = pairs.shape[0]
    na = angp.shape[0]
    m = nd + na
    M, J, Jfull = ws[0], ws[2], ws[3]
    w_eff, w_meas, target = np.empty(n), np.empty(n), np.empty(n)
    xv, xa = np.empty(n), np.empty(n)
    for i in range(n):
        if w[i] <= 0.0:
            w_eff[i], w_meas[i], target[i], xv[i], xa[i] = eps_weight, 0.0, 0.0, 0.0, 0.0
        else:
            w_eff[i], w_meas[i], target[i] = w[i], w[i], w[i] * q_star[i]
            xv[i], xa[i] = qd_star[i], qdd_star[i]
    dep = np.zeros(na, np.bool_)
    for j in range(na):
        dep[j] = w[n - na + j] <= 0.0
    q[:] = q_start
    phi, phi_try, t, ang = np.zeros(m), np.zeros(m), np.empty(m), np.empty(na)
    rhs, dq, q_try = np.empty(n), np.empty(n), np.empty(n)
    _set_dependent(q, dim, n_pts, angp, const, dep, ang)
    evaluate(q, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi, J, True)
    _mask(phi, J, rowptr, cols, nd, dep, True)
    converged = False
    iterations = 0
    for it in range(max_iterations):
        iterations = it + 1
        _normal(J, rowptr, cols, w_eff, alpha, M, ws)
        for r in range(m):
            t[r] = alpha * phi[r] + lam[r]
        _jtx(J, rowptr, cols, t, rhs)
        for i in range(n):
            rhs[i] = target[i] - w_meas[i] * q[i] - rhs[i]
        newton = False
        if it > 0:
            _hessian(M, lam, pairs, dim, n_pts)
            if _chol(M, ws):
                newton = True
            else:
                _normal(J, rowptr, cols, w_eff, alpha, M, ws)
        if not newton and not _chol(M, ws):
            return False, 0.0, 0.0, 0.0, iterations, False
        _solve(ws, rhs, dq)
        f0 = _merit(q, q_star, w_meas, phi, lam, alpha)
        step = 1.0
        tries = 8 if _max_abs(dq) > 1e4 * dq_tol else 0
        for _ in range(tries):
            for i in range(n):
                q_try[i] = q[i] + step * dq[i]
            evaluate(q_try, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi_try, J,
                     False)
            _mask(phi_try, J, rowptr, cols, nd, dep, False)
            if _merit(q_try, q_star, w_meas, phi_try, lam, alpha) <= f0:
                break
            step *= 0.5
        for i in range(n):
            dq[i] *= step
        if newton:
            _jx(J, rowptr, cols, dq, t)
            for r in range(m):
                lam[r] += alpha * (phi[r] + t[r])
        for i in range(n):
            q[i] = q[i] + dq[i]
        _set_dependent(q, dim, n_pts, angp, const, dep, ang)
        evaluate(q, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi, J, True)
        _mask(phi, J, rowptr, cols, nd, dep, True)
        if not newton:
            for r in range(m):
                lam[r] += alpha * phi[r]
        if _max_abs(dq) <= dq_tol and _max_abs(phi) <= phi_tol:
            converged = True
            break
    _normal(J, rowptr, cols, w_eff, alpha, M, ws)
    if not _chol(M, ws):
        return False, 0.0, 0.0, 0.0, iterations, False
    phi_full = np.zeros(m)
    evaluate(q, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi_full, Jfull, True)
    zeros = np.zeros(m)
    _refined(ws, J, rowptr, cols, w_meas, xv, zeros, alpha, refinements, qd)     # eq. (11)
    _rates(Jfull, rowptr, cols, qd, zeros, nd, dep, n)
    conv = np.empty(m)
    convective(q, qd, dim, n_pts, pairs, angp, const, conv)
    conv_masked = conv.copy()
    for j in range(na):
        if dep[j]:
            conv_masked[nd + j] = 0.0
    _refined(ws, J, rowptr, cols, w_meas, xa, conv_masked, alpha, refinements, qdd)  # (12)
    _rates(Jfull, rowptr, cols, qdd, conv, nd, dep, n)
    # The residuals as `_kernels.kcp` computes them (the same dense products, to the bit).
    res = math.sqrt(np.sum(phi_full * phi_full))
    v = Jfull @ qd
    vres = math.sqrt(np.sum(v * v))
    acc = Jfull @ qdd + conv
    ares = math.sqrt(np.sum(acc * acc))
    return True, res, vres, ares, iterations, converged


class SparseKcp:
    """
    `_kernels.kcp` by the nonzeros: the same arguments, the same results (to the bit).

    The Jacobian pattern and the work arrays are made once per constraint set (the
    ``pairs`` array of a projector's kernel arguments: a projector and each of its
    sub-projectors have their own).
    """

    def __init__(self):
        self._work = {}

    def work(self, n, dim, n_pts, pairs, angp):
        """(rowptr, cols, workspace) of n coordinates and the constraint set of ``pairs``."""
        work = self._work.get(id(pairs))
        if work is None or work[0] is not pairs or work[1] != n:
            rowptr, cols = jacobian_pattern(n, dim, n_pts, pairs, angp)
            work = (pairs, n, rowptr, cols, workspace(n, rowptr, cols))
            if len(self._work) >= 64:
                self._work.clear()
            self._work[id(pairs)] = work
        return work[2:]

    def __call__(self, q_star, qd_star, qdd_star, w, q_start, lam, alpha, dq_tol, phi_tol,
                 max_iterations, refinements, eps_weight, dim, n_pts, pairs, L2, angp, const):
        n = q_star.size
        rowptr, cols, ws = self.work(n, dim, n_pts, pairs, angp)
        q, qd, qdd, lam = np.empty(n), np.empty(n), np.empty(n), np.array(lam, float)
        ok, res, vres, ares, it, conv = kcp_fast(
            q_star, qd_star, qdd_star, w, q_start, alpha, dq_tol, phi_tol, max_iterations,
            refinements, eps_weight, dim, n_pts, pairs, L2, angp, const, rowptr, cols, ws,
            q, qd, qdd, lam)
        if not ok:
            raise np.linalg.LinAlgError('the normal matrix is not positive definite')
        return q, qd, qdd, lam, ws[3].copy(), res, vres, ares, it, conv
