"""
Compiled kernels of the EKF's kinematic solve (`kc_ros.core.kinematic_solve`).

`kinematic_solve` is `KinematicSolver.solve` in one call: Newton-Raphson on the dependent
coordinates with the independents held, chord steps and backtracking, on the constraint
kernels of `kc_ros.core._kernels`. The square dependent block is solved with LAPACK's LU
(``np.linalg.solve``: ``dgetrf`` and ``dgetrs``, the routines of ``scipy.linalg.lu_factor``
and ``lu_solve``) so that the numbers are those of the uncompiled solve to the last bit:
the EKF's decisions (repartitions, restarts) hang on thresholds, and a trial near one
would otherwise take another path. A chord step factorises its block again (the same
matrix, the same factors). The rates (several right-hand sides, whose LAPACK solve
depends on the layout) are left to the caller.
"""

import numpy as np
from numba import njit

from kc_ros.core.kcp_kernel import evaluate


@njit(cache=True)
def _block(J, rows, dep, A):
    for a in range(rows.size):
        for b in range(dep.size):
            A[a, b] = J[rows[a], dep[b]]


@njit(cache=True)
def _max_rows(phi, rows):
    s = 0.0
    for a in range(rows.size):
        v = abs(phi[rows[a]])
        if v > s:
            s = v
    return s


@njit(cache=True)
def _finite_block(A):
    for v in A.ravel():
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def _solve(A, B, out):
    """
    out = A^-1 B by LAPACK's LU; False where A has a zero pivot (`KinematicSolver.factor`).
    """
    try:
        out[:] = np.linalg.solve(A, B)
    except Exception:      # np.linalg.LinAlgError: singular
        return False
    return True


@njit(cache=True)
def _all_finite(x):
    for v in x:
        if not np.isfinite(v):
            return False
    return True


@njit(cache=True)
def kinematic_solve(q_start, z, ind, dep, rows, phi_tol, newton_iterations, halvings, slack,
                    dim, n_pts, pairs, L2, angp, const, rowptr, cols):
    """
    The Newton iteration of `KinematicSolver.solve` compiled, step for step.

    Returns
    -------
    q : ndarray, shape (n,)
        The solution, or the last iterate.
    phi, J : ndarray
        Phi and Phi_q at q.
    A : ndarray, shape (n_dep, n_dep)
        The dependent block of Phi_q at q (where converged: the rates, T = dq/dz and the
        condition number are computed from its LU by the caller, as before).
    iterations : int
    converged : bool

    """
    n = q_start.size
    k = ind.size
    nd = dep.size
    m = pairs.shape[0] + angp.shape[0]
    q = q_start.copy()
    for a in range(k):
        q[ind[a]] = z[a]
    phi = np.empty(m)
    J = np.zeros((m, n))      # written on its pattern only (rowptr, cols) from here on
    evaluate(q, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi, J, True)
    A = np.empty((nd, nd))
    r = np.empty(nd)
    dq = np.empty(nd)
    q0 = np.empty(nd)
    converged = nd == 0
    have_lu = False
    fresh = False
    iterations = 0
    new = 0.0
    for it in range(1, newton_iterations + 1):
        iterations = it
        if converged or not _all_finite(phi):
            break
        size = _max_rows(phi, rows)
        if size <= phi_tol:
            converged = True
            break
        if not have_lu:
            _block(J, rows, dep, A)
            have_lu = _finite_block(A)
            fresh = True
        # Chord steps: the block is kept while |Phi| falls tenfold a step.
        for a in range(nd):
            r[a] = phi[rows[a]]
        if have_lu:
            have_lu = _solve(A, r, dq)
        if not have_lu:
            break
        for a in range(nd):
            q0[a] = q[dep[a]]
        for _ in range(halvings + 1):       # backtracking on |Phi|
            for a in range(nd):
                q[dep[a]] = q0[a] - dq[a]
            evaluate(q, dim, n_pts, pairs, L2, angp, const, rowptr, cols, phi, J, True)
            new = _max_rows(phi, rows)
            if new < size or not _all_finite(phi):
                break
            for a in range(nd):
                dq[a] *= 0.5
        fresh = False
        if not new < 0.1 * size:
            have_lu = False
    if converged and rows.size < m:
        big = 0.0
        for v in phi:
            big = max(big, abs(v))
        if big > slack * phi_tol:
            converged = False        # the rows left out are not implied here
    if converged and nd > 0 and not fresh:
        _block(J, rows, dep, A)       # the rates need Phi_q at the solution
        converged = _finite_block(A)
    return q, phi, J, A, iterations, converged
