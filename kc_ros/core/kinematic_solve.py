"""
The kinematic solve of the EKF (`kc_ros.core.ekf`): the model's configuration from its
independent coordinates, and the choice of those coordinates.

The KC solve of Silva and Ambrosio with the independent coordinates z as the drivers:
Newton-Raphson on the dependent coordinates solves Phi(q) = 0 with q[z] held (from the
first-order update q_pred + T dz, so two or three factorisations a frame; chord steps
while the residual falls fast), and the factorisation at the solution gives
Phi_q qdot = 0 and Phi_q qddot = -Phidot_q qdot with qdot[z] = zdot, qddot[z] = zddot:
the outputs satisfy the constraints at all three levels. Redundant constraints (every
pair of a rigid body of four or more points) are reduced to a square, regular row block.

With numba the Newton iteration runs compiled (`kc_ros.core.ekf_kernels.kinematic_solve`,
LAPACK's LU as here: the same numbers to the last bit); the rates and T stay here.

The independent coordinates are the model's ``drivers`` when they determine the rest
(the four-bar's crank), otherwise a coordinate partition (Wehage and Haug, 1982): the
columns of Phi_q that are not pivots of a column-pivoted QR factorisation, point
coordinates preferred over angles (`partition`).
"""

import numpy as np
import scipy.linalg

from kc_ros.core.projector import Projection

# Newton iterations of the dependent coordinates (quadratic: 2-3 from the prediction).
_NEWTON_ITERATIONS = 12
# How far the redundant rows (not in the square block) may be off at a solution, in
# multiples of the projection tolerance.
_REDUNDANT_SLACK = 100.0
_HALVINGS = 4
# Angle columns are scaled by this before the pivoted QR, so that angles become dependent.
_ANGLE_PREFERENCE = 1e3
_getrf, _getrs = scipy.linalg.lapack.dgetrf, scipy.linalg.lapack.dgetrs


def partition(J, angle_columns, drivers=(), tol=1e-9):
    """
    Choose independent coordinates: the drivers, then the non-pivot columns of Phi_q.

    Parameters
    ----------
    J : ndarray, shape (n_constraints, n_coords)
        Phi_q at a consistent configuration.
    angle_columns : ndarray of int
        Columns of the angle coordinates (made dependent where possible).
    drivers : sequence of int
        Columns that must be independent (used only if together with the chosen rest
        they are as many as the degrees of freedom).

    Returns
    -------
    ndarray of int
        Sorted independent columns; their count is n_coords - rank(J).

    """
    n = J.shape[1]
    scale = np.ones(n)
    scale[np.asarray(angle_columns, int)] = _ANGLE_PREFERENCE
    Js = J * scale

    def non_pivots(cols):
        if not len(cols):
            return np.array([], int)
        if J.shape[0] == 0:
            return np.asarray(cols, int)
        _, R, piv = scipy.linalg.qr(Js[:, cols], mode='economic', pivoting=True)
        d = np.abs(np.diag(R))
        rank = int(np.sum(d > tol * (d[0] if d.size and d[0] > 0 else 1.0)))
        return np.asarray(cols, int)[piv[rank:]]

    all_cols = np.arange(n)
    free = non_pivots(all_cols)
    drivers = np.asarray(drivers, int)
    if drivers.size:
        rest = np.setdiff1d(all_cols, drivers)
        extra = non_pivots(rest)
        if drivers.size + extra.size == free.size:
            return np.sort(np.concatenate((drivers, extra)))
    return np.sort(free)


class KinematicSolver:
    """
    The model's configuration from independent coordinates, and its sensitivity to them.

    Parameters
    ----------
    model : Model
    projector : Projector
        A 'kcp' projector of the model: its tolerance ends Newton, its compiled kernels
        (where it has them) evaluate the constraints, and it projects a configuration
        Newton cannot complete (`nearest`).

    """

    def __init__(self, model, projector):
        self.model = model
        self.projector = projector
        self.cons = model.constraints
        self._marker_cols = model.n_markers * model.dimension
        self._dep_key = self._dep = None
        self._evaluate = self._convective_kernel = self._solve_kernel = None
        if projector.compiled:
            from kc_ros.core.ekf_kernels import kinematic_solve
            from kc_ros.core.kcp_kernel import convective, evaluate
            self._evaluate, self._convective_kernel = evaluate, convective
            self._solve_kernel = kinematic_solve
            self._pattern = projector.sparse_work()[:2]   # the sparse kernels' Jacobian pattern
        self._kargs = projector.kernel_args

    def constraints(self, q, want_jac=True):
        """Phi(q) and Phi_q(q), compiled where possible."""
        if self._evaluate is None:
            return self.cons.evaluate(q, jacobian=want_jac)
        cons = self.cons
        phi = np.empty(cons.n_constraints)
        J = np.zeros((cons.n_constraints, cons.n_coords))
        self._evaluate(np.asarray(q, float), *self._kargs, *self._pattern, phi, J, want_jac)
        return phi, J

    def jacobian(self, q):
        """Phi_q(q)."""
        return self.constraints(q)[1]

    def convective(self, q, qd):
        """Phidot_q qdot."""
        if self._convective_kernel is None:
            return self.cons.convective(q, qd)
        out = np.empty(self.cons.n_constraints)
        dim, n_pts, pairs, _, angp, const = self._kargs
        self._convective_kernel(q, qd, dim, n_pts, pairs, angp, const, out)
        return out

    def blocks(self, ind, J):
        """
        The dependent columns of ``ind``'s partition and a square row subset of them.

        Phi_q[:, dep] has full column rank (the dependents are the pivots of `partition`);
        where the constraints are redundant (every pair of a rigid body of 4+ markers) the
        pivot rows of a QR of its transpose give a square, non-singular block, and Newton on
        those rows satisfies the others too (they are consequences of them near the
        manifold).
        """
        key = ind.tobytes()
        if self._dep_key == key:
            return self._dep
        n = J.shape[1]
        dep = np.setdiff1d(np.arange(n), ind)
        if dep.size and J.shape[0] > dep.size:
            _, _, piv = scipy.linalg.qr(J[:, dep].T, mode='economic', pivoting=True)
            rows = np.sort(piv[:dep.size])
        else:
            rows = np.arange(J.shape[0])
        self._dep_key, self._dep = key, (dep, rows)
        return self._dep

    def factor(self, J, dep, rows):
        """LU of the square dependent block; None where it is singular or not finite."""
        A = J[np.ix_(rows, dep)]
        if not np.isfinite(A).all():
            return None
        lu = scipy.linalg.lu_factor(A, check_finite=False)
        if not np.all(np.abs(np.diag(lu[0])) > 0):
            return None
        return lu

    def rcond(self, lu, J, dep, rows):
        """Reciprocal condition number (1-norm) of the dependent block from its LU."""
        anorm = np.abs(J[np.ix_(rows, dep)]).sum(axis=0).max()
        rc, _ = scipy.linalg.lapack.dgecon(lu[0], anorm, norm='1')
        return float(rc)

    def solve(self, z, zd, zdd, q_start, ind, T_last=None):
        """
        Consistent q, qdot, qddot with the independents ``ind`` held at z, zdot, zddot.

        Newton-Raphson on the dependent coordinates from ``q_start`` (quadratic: two or
        three factorisations from the prediction), then the velocity and acceleration
        equations with the same factorisation: qdot = T zdot and
        qddot = T zddot - Phi_dep^-1 Phidot_q qdot, T = dq/dz.

        Returns
        -------
        Projection
            The consistent frame (finite, reported unconverged where Newton failed: the
            last iterate, the rates through ``T_last`` where it fits).
        T : ndarray, shape (n_coords, k)
        rcond : float
            Reciprocal condition number of the dependent block (0 where unconverged).

        """
        if self._solve_kernel is not None:
            return self._solve_compiled(z, zd, zdd, q_start, ind, T_last)
        n, k = self.model.n_coords, ind.size
        q = np.array(q_start, float)
        q[ind] = z
        phi, J = self.constraints(q)
        dep, rows = self.blocks(ind, J)
        converged, lu, fresh, iterations = False, None, False, 0
        if not dep.size:
            converged = True
        for iterations in range(1, _NEWTON_ITERATIONS + 1):
            if converged or not np.isfinite(phi).all():
                break
            r = phi[rows]
            size = np.abs(r).max(initial=0.0)
            if size <= self.projector.phi_tol:
                converged = True
                break
            if lu is None:
                lu, fresh = self.factor(J, dep, rows), True
                if lu is None:
                    break
            # Chord steps: the factorisation is kept while |Phi| falls at least tenfold a
            # step (from the first-order update it falls ~100-fold); else it is renewed.
            dq = scipy.linalg.lu_solve(lu, r, check_finite=False)
            q0 = q[dep].copy()
            for _ in range(_HALVINGS + 1):       # backtracking on |Phi| (rarely taken)
                q[dep] = q0 - dq
                phi, J = self.constraints(q)
                new = np.abs(phi[rows]).max(initial=0.0)
                if new < size or not np.isfinite(phi).all():
                    break
                dq = 0.5 * dq
            fresh = False
            if not new < 0.1 * size:
                lu = None
        if converged and rows.size < phi.size and \
                np.abs(phi).max() > _REDUNDANT_SLACK * self.projector.phi_tol:
            # The rows left out are not implied here (the constraints' redundancy changed:
            # a partition taken at a degenerate configuration): not a solution.
            converged = False
        if converged and dep.size and not fresh:
            lu = self.factor(J, dep, rows)       # the rates need Phi_q at the solution
            converged = lu is not None
        T = np.zeros((n, k))
        T[ind, np.arange(k)] = 1.0
        qd, qdd = np.full(n, np.nan), np.full(n, np.nan)
        if converged:
            if lu is not None:
                T[dep] = -scipy.linalg.lu_solve(lu, J[np.ix_(rows, ind)], check_finite=False)
            qd = T @ zd
            c = self.convective(q, qd)
            qdd = T @ zdd
            if lu is not None:
                qdd[dep] -= scipy.linalg.lu_solve(lu, c[rows], check_finite=False)
            res = (float(np.linalg.norm(phi)), float(np.linalg.norm(J @ qd)),
                   float(np.linalg.norm(J @ qdd + c)))
            rcond = self.rcond(lu, J, dep, rows) if lu is not None else 1.0
        else:
            q, qd, qdd, T, res = self._unconverged(q, z, zd, zdd, q_start, ind, T, T_last)
            rcond = 0.0
        proj = Projection(q, qd, qdd, np.zeros(self.cons.n_constraints), *res, iterations,
                          converged, np.zeros(n, bool))
        return proj, T, rcond

    def _unconverged(self, q, z, zd, zdd, q_start, ind, T, T_last):
        """
        What an unconverged solve reports; the outputs stay finite: the last iterate (or
        the start) and the rates through the last frame's T.
        """
        if not np.isfinite(q).all():
            q = np.array(q_start, float)
            q[ind] = z
        if T_last is not None and T_last.shape[1] == ind.size:
            T = T_last
        qd, qdd = T @ zd, T @ zdd
        phi, J = self.constraints(q)
        return q, qd, qdd, T, (float(np.linalg.norm(phi)), float(np.linalg.norm(J @ qd)), np.nan)

    def _solve_compiled(self, z, zd, zdd, q_start, ind, T_last):
        """`solve` with its Newton iteration compiled (`kc_ros.core.ekf_kernels`)."""
        z = np.ascontiguousarray(z, float)
        q_start = np.asarray(q_start, float)
        if self._dep_key != ind.tobytes():
            q = q_start.copy()
            q[ind] = z
            self.blocks(ind, self.jacobian(q))
        dep, rows = self._dep
        q, phi, J, A, iterations, converged = self._solve_kernel(
            q_start, z, ind, dep, rows, self.projector.phi_tol, _NEWTON_ITERATIONS, _HALVINGS,
            _REDUNDANT_SLACK, *self._kargs, *self._pattern)
        n, k = q.size, ind.size
        T = np.zeros((n, k))
        T[ind, np.arange(k)] = 1.0
        if converged:
            # as `solve` from here: LAPACK's LU of the block at the solution (lu_factor's
            # dgetrf, lu_solve's dgetrs)
            lu, piv, _ = _getrf(A)
            if dep.size:
                T[dep] = -_getrs(lu, piv, J[np.ix_(rows, ind)])[0]
            qd = T @ zd
            c = self.convective(q, qd)
            qdd = T @ zdd
            if dep.size:
                qdd[dep] -= _getrs(lu, piv, c[rows])[0]
            res = (float(np.linalg.norm(phi)), float(np.linalg.norm(J @ qd)),
                   float(np.linalg.norm(J @ qdd + c)))
            rcond = 1.0
            if dep.size:
                anorm = np.abs(A).sum(axis=0).max()
                rcond = float(scipy.linalg.lapack.dgecon(lu, anorm, norm='1')[0])
        else:
            q, qd, qdd, T, res = self._unconverged(q, z, zd, zdd, q_start, ind, T, T_last)
            rcond = 0.0
        proj = Projection(q, qd, qdd, np.zeros(self.cons.n_constraints), *res, iterations,
                          bool(converged), np.zeros(n, bool))
        return proj, T, rcond

    def nearest(self, q, qd, qdd):
        """
        The KCP projection of q, qdot, qddot (weights on the points, the angles follow).

        For a frame whose independents Newton cannot complete: it always has a solution,
        the nearest consistent configuration to the first-order update of every point.
        """
        w = np.zeros(self.model.n_coords)
        w[:self.model.n_points * self.model.dimension] = 1.0
        if not self.model.n_points * self.model.dimension:
            w[:] = 1.0
        return self.projector.project(q, qd, qdd, w, q_start=q)

    def sensitivity(self, J, ind):
        """
        T = dq/dz from Phi_q at a consistent q (T[ind] = I, Phi_q T = 0), shape (n_coords, k),
        and the LU of the dependent block (None if none or singular).
        """
        dep, rows = self.blocks(ind, J)
        T = np.zeros((J.shape[1], ind.size))
        T[ind, np.arange(ind.size)] = 1.0
        lu = None
        if dep.size:
            lu = self.factor(J, dep, rows)
            if lu is not None:
                T[dep] = -scipy.linalg.lu_solve(lu, J[np.ix_(rows, ind)], check_finite=False)
            else:     # a singular block (the partition is changed next): least norm
                T[dep] = -np.linalg.lstsq(J[:, dep], J[:, ind], rcond=None)[0]
        return T, lu

    def marker_scales(self, T):
        """How far the markers move per unit of each independent coordinate (>= tiny)."""
        dim = self.model.dimension
        Tm = T[:self._marker_cols].reshape(self.model.n_markers, dim, -1)
        g = np.sqrt((Tm ** 2).sum(axis=1)).max(axis=0)
        # A coordinate the markers hardly see (a free joint centre direction) gets a typical
        # scale: dividing by ~0 would blow its process noise, and the covariance, up.
        typical = float(np.median(g)) if g.size else 1.0
        return np.maximum(g, 0.1 * typical)
