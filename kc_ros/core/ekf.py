"""
An extended Kalman filter on the model's independent coordinates (``method: ekf``).

The state is a set of independent coordinates z of the model (as many as it
has degrees of freedom), with their velocities and accelerations, moving with
constant acceleration disturbed by white jerk (`kc_ros.core.kalman`). The markers
are the measurements; a missing or rejected marker is simply not part of the
frame's measurement vector. Everything else comes from the kinematic solver,
the KC solve of Silva and Ambrosio with z as the drivers: Newton-Raphson on
the dependent coordinates solves Phi(q) = 0 with q[z] held (from the
first-order update q_pred + T dz, so two or three factorisations a frame;
chord steps while the residual falls fast), and the factorisation at the
solution gives Phi_q qdot = 0 and Phi_q qddot = -Phidot_q qdot with
qdot[z] = zdot, qddot[z] = zddot: the outputs satisfy the constraints at all
three levels. Redundant constraints (every pair of a rigid body of four or
more points) are reduced to a square, regular row block.

The independent coordinates are the model's ``drivers`` when they determine
the rest (the four-bar's crank), otherwise a coordinate partition
(Wehage and Haug, 1982): the columns of Phi_q that are not pivots of a
column-pivoted QR factorisation, point coordinates preferred over angles. A
partition degrades as the model moves (the dependent block of Phi_q becomes
ill-conditioned); the filter changes to a fresh one when the block's
condition number or |T| has grown, and carries its state and covariance over
through the tangent map dz' = T[z'] dz, T = dq/dz.

An update can leave the domain of the independents (no dependents satisfy
the constraints with them: a large innovation on a small body, a 6 cm foot
moving 8 cm a frame): Newton then fails, and the first-order update of every
coordinate is projected onto the model instead (`ModelEKF.nearest`, counted in
``nearest_frames``); the partition is changed there.

Per frame the prediction is q + h qdot + h^2/2 qddot of the last consistent
frame (on the manifold to O(h^3)), the measurement Jacobian dmarkers/dz the
marker rows of T at the last frame.
"""

import math

import numpy as np
import scipy.linalg

from kc_ros.core.kalman import FixedLag, jerk_covariance, transition
from kc_ros.core.projector import Projection

# A partition is changed when |T| grows past this multiple of its size at the partition,
_REPARTITION_GROWTH = 3.0
# or when the dependent block's reciprocal condition number falls below this fraction of
# its value at the partition.
_CONDITION_DROP = 0.2
# Newton iterations of the dependent coordinates (quadratic: 2-3 from the prediction).
_NEWTON_ITERATIONS = 12
# How far the redundant rows (not in the square block) may be off at a solution, in
# multiples of the projection tolerance.
_REDUNDANT_SLACK = 100.0
_HALVINGS = 4
# Frames after a (re)start whose innovations do not count in the likelihood.
_BURN_IN = 10
# Angle columns are scaled by this before the pivoted QR, so that angles become dependent.
_ANGLE_PREFERENCE = 1e3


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


class ModelEKF:
    """
    The filter of one stream: state, covariance and partition.

    Parameters
    ----------
    model : Model
    projector : Projector
        A 'kcp' projector of the model: its tolerance ends Newton, its compiled kernels
        evaluate the constraints, and it projects an update Newton cannot complete.
    process_noise : float
        Jerk spectral density of the markers' motion, m^2 / s^5; each independent
        coordinate gets it divided by the square of how far the markers move per unit of
        it (so an angle is scaled by a radius).
    measurement_sd : float
        Standard deviation of a marker coordinate, m.
    keep : int or None
        Frames kept for fixed-lag or whole-trial smoothing (0 = filter only).

    """

    def __init__(self, model, projector, process_noise, measurement_sd, keep=0):
        self.model = model
        self.projector = projector
        self.cons = model.constraints
        self.process_noise = float(process_noise)
        self.r = float(measurement_sd) ** 2
        self._marker_cols = model.n_markers * model.dimension
        self.lag = FixedLag(keep) if keep != 0 else None
        self.repartitions = 0
        self.nearest_frames = 0   # frames whose update had to be projected (`nearest`)
        self._dep_key = self._dep = None
        self._process_key = None
        self._evaluate = self._convective_kernel = None
        if projector._kernel is not None:
            from kc_ros.core._kernels import convective, evaluate
            self._evaluate, self._convective_kernel = evaluate, convective
        self.last_T, self.last_rcond = None, 1.0
        self.factors = None       # marker factors of the last update (0 = not used)
        self.loglik = 0.0         # log-likelihood of the innovations (after a burn-in)
        self.loglik_terms = 0
        self.reset()

    def reset(self):
        """Forget the stream."""
        self.ind = None
        self.x = None
        self.P = None
        self.T = None
        self.q = self.qd = self.qdd = None
        if self.lag is not None:
            self.lag.reset()

    # -- the kinematic solver -----------------------------------------------------------
    def _constraints(self, q, want_jac=True):
        """Phi(q) and Phi_q(q), compiled where possible."""
        if self._evaluate is None:
            return self.cons.evaluate(q, jacobian=want_jac)
        cons = self.cons
        phi = np.empty(cons.n_constraints)
        J = np.empty((cons.n_constraints, cons.n_coords))
        self._evaluate(np.asarray(q, float), *self.projector._kargs, phi, J, want_jac)
        return phi, J

    def _jacobian(self, q):
        return self._constraints(q)[1]

    def _convective(self, q, qd):
        if self._convective_kernel is None:
            return self.cons.convective(q, qd)
        out = np.empty(self.cons.n_constraints)
        dim, n_pts, pairs, _, angp, const = self.projector._kargs
        self._convective_kernel(q, qd, dim, n_pts, pairs, angp, const, out)
        return out

    def _blocks(self, ind, J):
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

    def _factor(self, J, dep, rows):
        """LU of the square dependent block; None where it is singular or not finite."""
        A = J[np.ix_(rows, dep)]
        if not np.isfinite(A).all():
            return None
        lu = scipy.linalg.lu_factor(A, check_finite=False)
        if not np.all(np.abs(np.diag(lu[0])) > 0):
            return None
        return lu

    def _rcond(self, lu, J, dep, rows):
        """Reciprocal condition number (1-norm) of the dependent block from its LU."""
        anorm = np.abs(J[np.ix_(rows, dep)]).sum(axis=0).max()
        rc, _ = scipy.linalg.lapack.dgecon(lu[0], anorm, norm='1')
        return float(rc)

    def solve(self, z, zd, zdd, q_start, ind=None):
        """
        Consistent q, qdot, qddot with the independents held at z, zdot, zddot.

        Newton-Raphson on the dependent coordinates from ``q_start`` (quadratic: two or
        three factorisations from the prediction), then the velocity and acceleration
        equations with the same factorisation: qdot = T zdot and
        qddot = T zddot - Phi_dep^-1 Phidot_q qdot, T = dq/dz (kept in ``last_T``).
        """
        ind = self.ind if ind is None else ind
        n, k = self.model.n_coords, ind.size
        q = np.array(q_start, float)
        q[ind] = z
        phi, J = self._constraints(q)
        dep, rows = self._blocks(ind, J)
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
                lu, fresh = self._factor(J, dep, rows), True
                if lu is None:
                    break
            # Chord steps: the factorisation is kept while |Phi| falls at least tenfold a
            # step (from the first-order update it falls ~100-fold); else it is renewed.
            dq = scipy.linalg.lu_solve(lu, r, check_finite=False)
            q0 = q[dep].copy()
            for _ in range(_HALVINGS + 1):       # backtracking on |Phi| (rarely taken)
                q[dep] = q0 - dq
                phi, J = self._constraints(q)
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
            lu = self._factor(J, dep, rows)       # the rates need Phi_q at the solution
            converged = lu is not None
        T = np.zeros((n, k))
        T[ind, np.arange(k)] = 1.0
        qd, qdd = np.full(n, np.nan), np.full(n, np.nan)
        if converged:
            if lu is not None:
                T[dep] = -scipy.linalg.lu_solve(lu, J[np.ix_(rows, ind)], check_finite=False)
            qd = T @ zd
            c = self._convective(q, qd)
            qdd = T @ zdd
            if lu is not None:
                qdd[dep] -= scipy.linalg.lu_solve(lu, c[rows], check_finite=False)
            res = (float(np.linalg.norm(phi)), float(np.linalg.norm(J @ qd)),
                   float(np.linalg.norm(J @ qdd + c)))
            self.last_rcond = self._rcond(lu, J, dep, rows) if lu is not None else 1.0
        else:
            # Reported unconverged; the outputs stay finite: the last iterate (or the
            # start) and the rates through the last frame's T.
            if not np.isfinite(q).all():
                q = np.array(q_start, float)
                q[ind] = z
            if self.T is not None and self.T.shape[1] == k:
                T = self.T
            qd, qdd = T @ zd, T @ zdd
            phi, J = self._constraints(q)
            res = (float(np.linalg.norm(phi)), float(np.linalg.norm(J @ qd)), np.nan)
            self.last_rcond = 0.0
        self.last_T = T
        return Projection(q, qd, qdd, np.zeros(self.cons.n_constraints), *res, iterations,
                          converged, np.zeros(n, bool))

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

    def sensitivity(self, q, ind):
        """T = dq/dz at a consistent q, shape (n_coords, k): T[ind] = I, Phi_q T = 0."""
        return self._sensitivity(self._jacobian(q), ind)[0]

    def _sensitivity(self, J, ind):
        """T from Phi_q, and the LU of the dependent block (None if none or singular)."""
        dep, rows = self._blocks(ind, J)
        T = np.zeros((J.shape[1], ind.size))
        T[ind, np.arange(ind.size)] = 1.0
        lu = None
        if dep.size:
            lu = self._factor(J, dep, rows)
            if lu is not None:
                T[dep] = -scipy.linalg.lu_solve(lu, J[np.ix_(rows, ind)], check_finite=False)
            else:     # a singular block (the partition is changed next): least norm
                T[dep] = -np.linalg.lstsq(J[:, dep], J[:, ind], rcond=None)[0]
        return T, lu

    def _scales(self, T):
        """How far the markers move per unit of each independent coordinate (>= tiny)."""
        dim = self.model.dimension
        Tm = T[:self._marker_cols].reshape(self.model.n_markers, dim, -1)
        g = np.sqrt((Tm ** 2).sum(axis=1)).max(axis=0)
        # A coordinate the markers hardly see (a free joint centre direction) gets a typical
        # scale: dividing by ~0 would blow its process noise, and the covariance, up.
        typical = float(np.median(g)) if g.size else 1.0
        return np.maximum(g, 0.1 * typical)

    # -- the filter ---------------------------------------------------------------------
    def start(self, q, tag=None, sd=(10.0, 100.0)):
        """
        (Re)start from one consistent configuration, at rest with broad priors.

        ``sd`` are the prior standard deviations of the markers' velocity (m/s) and
        acceleration (m/s^2).
        """
        ind = partition(self._jacobian(q), self.model.angle_index, self.model.driver_index)
        self._adopt(ind, q)
        k = ind.size
        g = self._scales(self.T)
        self.x = np.concatenate((q[ind], np.zeros(2 * k)))
        self.P = np.diag(np.concatenate((self.r / g ** 2, (sd[0] / g) ** 2, (sd[1] / g) ** 2)))
        self.q, self.qd, self.qdd = q.copy(), np.zeros_like(q), np.zeros_like(q)
        self._since_start = 0
        if self.lag is not None:
            self.lag.push(self.x, None, None, (tag, ind))

    def _process(self, h):
        key = (round(h, 9), self.ind.tobytes(), self._q_per.tobytes())   # h to the ns
        if self._process_key != key:       # mostly the same h and partition: keep them
            k = self.ind.size
            self._process_key = key
            self._FQ = (np.kron(transition(h), np.eye(k)),
                        np.kron(jerk_covariance(h), np.diag(self._q_per)))
        return self._FQ

    def prediction(self, h):
        """The predicted consistent-to-O(h^3) configuration of the next frame."""
        return self.q + h * self.qd + (0.5 * h * h) * self.qdd

    def predicted_marker_sd(self, h):
        """Standard deviation of each predicted marker position (m), shape (n_markers,)."""
        F, Q = self._process(h)
        k = self.ind.size
        Pp = (F @ self.P @ F.T + Q)[:k, :k]
        Tm = self.T[:self._marker_cols]
        var = ((Tm @ Pp) * Tm).sum(axis=1).reshape(self.model.n_markers, -1).sum(axis=1)
        return np.sqrt(np.maximum(var, 0.0))

    def step(self, h, markers, factors, tag=None):
        """
        One frame: predict, update with the seen markers, solve the model.

        Parameters
        ----------
        h : float
            Seconds since the last frame.
        markers : ndarray, shape (n_markers, dim)
            NaN = not seen.
        factors : ndarray, shape (n_markers,)
            Weight of each marker (0 = skip; below 1 inflates its measurement variance).

        Returns
        -------
        Projection
            The consistent frame (also kept as the next frame's linearisation point).

        """
        self._since_start += 1
        F, Q = self._process(h)
        xp = F @ self.x
        Pp = F @ self.P @ F.T + Q
        q_pred = self.prediction(h)
        x, P, proj, loglik, projected = self._measure(xp, Pp, q_pred, markers, factors)
        self.factors = factors
        if loglik is not None and self._since_start >= _BURN_IN:
            self.loglik += loglik
            self.loglik_terms += 1
        if projected:
            self.nearest_frames += 1
        gain_prev = None
        if self.lag is not None:
            gain_prev = scipy.linalg.solve(Pp, F @ self.P, assume_a='pos').T
        self.x, self.P = x, P
        maps = None
        if proj.converged:
            self.q, self.qd, self.qdd = proj.q.copy(), proj.qd.copy(), proj.qdd.copy()
            self.T = self.last_T
            if self._degraded():
                maps = self._repartition(self.q, self.qd, self.qdd, self.T)
                if maps is not None:
                    xp, self.P = maps.state(xp), maps.covariance(self.P)
                    self.x = maps.state(self.x)      # exactly the frame's new state
        if self.lag is not None:
            # Stored in the partition of the frame; the backward pass maps back.
            self.lag.push(self.x, xp, gain_prev, (tag, self.ind),
                          None if maps is None else maps.back)
        return proj

    def _measure(self, xp, Pp, q_pred, markers, factors):
        """
        The update of one frame from the prediction, not yet committed.

        Returns x, P, the consistent frame, the innovations' log-likelihood (None without
        a measurement) and whether the update had to be projected (`nearest`).
        """
        k = self.ind.size
        dim = self.model.dimension
        use = (np.isfinite(markers).all(axis=1) & (factors > 0))
        rows = np.flatnonzero(np.repeat(use, dim))
        x, P, loglik = xp, Pp, None
        if rows.size:
            y = markers.reshape(-1)[rows] - q_pred[rows]            # innovation
            H = self.T[rows]                                       # dmarkers / dz
            R = self.r / np.repeat(factors, dim)[rows]
            PHt = Pp[:, :k] @ H.T
            S = H @ PHt[:k] + np.diag(R)
            try:
                cf = scipy.linalg.cho_factor(S, check_finite=False)
                K = scipy.linalg.cho_solve(cf, PHt.T, check_finite=False).T
                # log N(y; 0, S), for the choice of the noise levels ('auto')
                loglik = -0.5 * (2.0 * np.log(np.diag(cf[0])).sum()
                                 + y @ scipy.linalg.cho_solve(cf, y)
                                 + y.size * math.log(2.0 * math.pi))
            except np.linalg.LinAlgError:
                K = PHt @ np.linalg.pinv(S)
            x = xp + K @ y
            P = Pp - K @ PHt.T
            P = 0.5 * (P + P.T)
        # Newton starts from the first-order update of every coordinate.
        q_lin = q_pred + self.T @ (x[:k] - q_pred[self.ind])
        proj = self.solve(x[:k], x[k:2 * k], x[2 * k:], q_lin)
        projected = False
        if not proj.converged:
            # The update left the domain of the independents (no dependents satisfy the
            # constraints with them: a large innovation on a small body): every coordinate
            # moved to first order, then projected (`nearest`); that is the state.
            proj = self.nearest(q_lin, self.T @ x[k:2 * k], self.T @ x[2 * k:])
            if proj.converged:
                ind = self.ind
                x = np.concatenate((proj.q[ind], proj.qd[ind], proj.qdd[ind]))
                # The partition is changed next (last_rcond is 0); its covariance map is
                # the last frame's T: at the projection T may be singular (the projection
                # lands on the edge of the old independents' domain).
                self.last_T = self.T
                projected = True
        return x, P, proj, loglik, projected

    def _adopt(self, ind, q, T=None):
        """Make ``ind`` the partition at the consistent q (T = dq/dz there, if known)."""
        self.ind = ind
        J = self._jacobian(q)
        dep, rows = self._blocks(ind, J)
        if T is None:
            T, lu = self._sensitivity(J, ind)
        else:
            lu = self._factor(J, dep, rows) if dep.size else None
        self.T = T
        self._t_size = np.abs(T).max()
        self._rcond0 = self._rcond(lu, J, dep, rows) if lu is not None else 1.0
        self._q_per = self.process_noise / self._scales(self.T) ** 2

    def _repartition(self, q, qd, qdd, T_old):
        """
        A fresh partition at the consistent frame (q, qd, qdd), or None where it is the
        present one.

        Returns the `_Change` that maps stacked states (z, zdot, zddot) and covariances
        from the old independents to the new ones, affinely about the frame: the frame's
        own state maps to its new one exactly (accelerations with their convective part:
        qddot[new] is not T_old[new] zddot_old), differences by the tangent map
        T_old[new]; and differences back by T_new[old].
        """
        new = partition(self._jacobian(q), self.model.angle_index, self.model.driver_index)
        if np.array_equal(new, self.ind):
            self._adopt(self.ind, q, T_old)     # still the best columns: a new reference
            return None
        old = self.ind
        T_new = self.sensitivity(q, new)
        change = _Change(np.kron(np.eye(3), T_old[new]), np.kron(np.eye(3), T_new[old]),
                         np.concatenate((q[old], qd[old], qdd[old])),
                         np.concatenate((q[new], qd[new], qdd[new])))
        self._adopt(new, q, T_new)
        self.repartitions += 1
        return change

    def _degraded(self):
        """Whether the partition has degraded since it was chosen (|T| or conditioning)."""
        return (np.abs(self.T).max() > _REPARTITION_GROWTH * max(self._t_size, 1.0)
                or self.last_rcond < _CONDITION_DROP * self._rcond0)

    def solve_state(self, x, ind, q_start):
        """
        `solve` for a stacked state (z, zdot, zddot) in the independents ``ind`` (a smoothed
        frame), Newton started from the first-order move of the consistent ``q_start``.
        """
        k = ind.size
        q0 = np.asarray(q_start, float)
        T = self.sensitivity(q0, ind)
        q_lin = q0 + T @ (x[:k] - q0[ind])
        proj = self.solve(x[:k], x[k:2 * k], x[2 * k:], q_lin, ind)
        if not proj.converged:       # as for an update: the nearest consistent frame
            proj = self.nearest(q_lin, T @ x[k:2 * k], T @ x[2 * k:])
        return proj


class _Change:
    """A change of independent coordinates at one consistent frame."""

    def __init__(self, G, back, x_old, x_new):
        self.G, self.back = G, back
        self._ref_old, self._ref_new = x_old, x_new     # the frame's stacked states

    def state(self, x):
        """A stacked state in the new coordinates (affinely about the frame)."""
        return self.G @ (x - self._ref_old) + self._ref_new

    def covariance(self, P):
        return self.G @ P @ self.G.T
