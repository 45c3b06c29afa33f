"""
Compiled KC (Silva and Ambrosio, eqs. 7-8): drivers held, Newton-Raphson for the rest.

Each Newton step, and the velocity and acceleration solves, is the least-norm
least-squares solution of Phi_q[:, u] x = b over the non-driver columns u, as
``np.linalg.lstsq`` gives it. Where the drivers determine the rest and the columns are
well conditioned (the four-bar's crank), that is the solution of the normal equations
M x = Phi_q[:, u]^T b, M = Phi_q[:, u]^T Phi_q[:, u], by a Cholesky factor of M within
its envelope (block-sparse: a body couples only its points), refined once: the same to
rounding, at a fraction of the cost. Where M is singular or nearly so (free directions,
such as a floating root when only joint angles drive: the least-norm choice among many
solutions, which a factor of M does not give to rounding) the SVD solve of
``np.linalg.lstsq`` (LAPACK ``gelsd``, NumPy's cut-off) is kept, in the compiled loop.
"""

import math

import numpy as np
from numba import njit

from kc_ros.core._kernels import _chol_solve, _normal_matrix, convective, evaluate

_EPS = np.finfo(np.float64).eps


@njit(cache=True)
def normal_matrix(A, M):
    """M = A^T A (`_kernels._normal_matrix` without weights, alpha 1: the same arithmetic)."""
    _normal_matrix(A, np.zeros(A.shape[1]), 1.0, M)


@njit(cache=True)
def cholesky_ratio(M, L):
    """
    Lower Cholesky factor L of M within its envelope, and its smallest pivot ratio.

    The ratio is min_j pivot_j^2 / M[j, j] (1 for an orthogonal A, about 1 / cond(A)^2
    at worst): 0 where M is not positive definite (L then unusable).
    """
    n = M.shape[0]
    first = np.empty(n, np.int64)
    for i in range(n):
        f = i
        for j in range(i):
            if M[i, j] != 0.0:
                f = j
                break
        first[i] = f
    L[:, :] = 0.0
    ratio = 1.0
    for i in range(n):
        fi = first[i]
        for j in range(fi, i + 1):
            k0 = max(fi, first[j])
            s = M[i, j]
            for k in range(k0, j):
                s -= L[i, k] * L[j, k]
            if j < i:
                L[i, j] = s / L[j, j]
            elif s > 0.0 and M[i, i] > 0.0 and np.isfinite(s):
                L[i, i] = math.sqrt(s)
                ratio = min(ratio, s / M[i, i])
            else:
                return 0.0
    return ratio


@njit(cache=True)
def least_norm(A, M, L, regular, b):
    """
    The least-norm least-squares solution of A x = b: by the Cholesky factor L of
    M = A^T A where ``regular``, else by ``np.linalg.lstsq``.
    """
    if not regular:
        # NumPy's default cut-off (rcond=None)
        return np.linalg.lstsq(A, b, _EPS * max(A.shape[0], A.shape[1]))[0]
    n = A.shape[1]
    g = A.T @ b
    x = np.zeros(n)
    dx = np.empty(n)
    r = g.copy()
    for _ in range(2):        # one step of iterative refinement
        _chol_solve(L, r, dx)
        x = x + dx
        r = g - M @ x
    return x


@njit(cache=True)
def _factor(J, u, Ju, M, L, regular_tol):
    """Ju = J[:, u], its normal matrix and factor; whether that is well conditioned."""
    for r in range(J.shape[0]):
        for a in range(u.size):
            Ju[r, a] = J[r, u[a]]
    if Ju.shape[0] < Ju.shape[1] or not np.isfinite(Ju).all():
        return False
    normal_matrix(Ju, M)
    return cholesky_ratio(M, L) > regular_tol


@njit(cache=True)
def kc_project(q_star, qd_star, qdd_star, q_start, d, u, dq_tol, phi_tol, max_iterations,
               regular_tol, dim, n_pts, pairs, L2, angp, const):
    """
    KC of one frame (`kc_ros.core.projector.Projector._kc`, compiled).

    Returns q, qd, qdd, Phi(q), Phi_q(q), Phidot_q qdot, iterations, converged.
    """
    n = q_start.size
    m = pairs.shape[0] + angp.shape[0]
    nu = u.size
    q = q_start.copy()
    for a in range(d.size):
        q[d[a]] = q_star[d[a]]                 # drivers held at measured values
    phi = np.empty(m)
    J = np.empty((m, n))
    evaluate(q, dim, n_pts, pairs, L2, angp, const, phi, J, True)
    Ju = np.empty((m, nu))
    M = np.empty((nu, nu))
    L = np.empty((nu, nu))
    converged = False
    iterations = 0
    for it in range(1, max_iterations + 1):
        iterations = it
        regular = _factor(J, u, Ju, M, L, regular_tol)
        dq = least_norm(Ju, M, L, regular, phi)                 # eq. (7), least norm
        big = 0.0
        for a in range(nu):
            q[u[a]] -= dq[a]
            v = abs(dq[a])
            big = v if v > big or not v == v else big
        evaluate(q, dim, n_pts, pairs, L2, angp, const, phi, J, True)
        small = big == big and big <= dq_tol
        if small:
            for v in phi:
                if not abs(v) <= phi_tol:
                    small = False
                    break
        if small:
            converged = True
            break
    regular = _factor(J, u, Ju, M, L, regular_tol)
    qd = _rates(J, Ju, M, L, regular, d, u, qd_star, np.zeros(m))
    c = np.empty(m)
    convective(q, qd, dim, n_pts, pairs, angp, const, c)
    qdd = _rates(J, Ju, M, L, regular, d, u, qdd_star, -c)
    return q, qd, qdd, phi, J, c, iterations, converged


@njit(cache=True)
def _rates(J, Ju, M, L, regular, d, u, star, rhs):
    """
    Rates of eq. (8): the drivers d at their measured values ``star``, the others u the
    least-norm solution of J x = rhs - J_d star_d (``rhs`` is changed).
    """
    out = np.zeros(J.shape[1])
    for a in range(d.size):
        out[d[a]] = star[d[a]]
        for r in range(J.shape[0]):
            rhs[r] -= J[r, d[a]] * out[d[a]]
    x = least_norm(Ju, M, L, regular, rhs)
    for a in range(u.size):
        out[u[a]] = x[a]
    return out
