"""
An extended Kalman filter on the model's independent coordinates (``method: ekf``).

The state is a set of independent coordinates z of the model (as many as it
has degrees of freedom), with their velocities and accelerations, moving with
constant acceleration disturbed by white jerk (`kc_ros.core.kalman`). The markers
are the measurements; a missing or rejected marker is simply not part of the
frame's measurement vector. Everything else comes from the kinematic solver
(`kc_ros.core.kinematic_solve`), the KC solve of Silva and Ambrosio with z as
the drivers: the outputs satisfy the constraints at all three levels. The
independent coordinates are the model's ``drivers`` when they determine the
rest, otherwise a coordinate partition (Wehage and Haug, 1982,
`kc_ros.core.kinematic_solve.partition`). A partition degrades as the model
moves (the dependent block of Phi_q becomes ill-conditioned); the filter
changes to a fresh one when the block's condition number or |T| has grown,
and carries its state and covariance over through the tangent map
dz' = T[z'] dz, T = dq/dz.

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
from kc_ros.core.kinematic_solve import KinematicSolver, partition

# A partition is changed when |T| grows past this multiple of its size at the partition,
_REPARTITION_GROWTH = 3.0
# or when the dependent block's reciprocal condition number falls below this fraction of
# its value at the partition.
_CONDITION_DROP = 0.2
# Frames after a (re)start whose innovations do not count in the likelihood.
_BURN_IN = 10
_potrf, _potrs = scipy.linalg.lapack.dpotrf, scipy.linalg.lapack.dpotrs

__all__ = ['ModelEKF', 'partition']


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
        self.solver = KinematicSolver(model, projector)
        self._process_key = None
        self._pp_cache = None     # (P, F, F P F^T + Q) of the coming frame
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

    # -- the kinematic solve (`kc_ros.core.kinematic_solve`) ------------------------------
    def solve(self, z, zd, zdd, q_start, ind=None):
        """
        Consistent q, qdot, qddot with the independents held at z, zdot, zddot.

        `KinematicSolver.solve` in the partition ``ind`` (the filter's by default); T = dq/dz
        is kept in ``last_T``.
        """
        ind = self.ind if ind is None else ind
        proj, self.last_T, self.last_rcond = self.solver.solve(z, zd, zdd, q_start, ind,
                                                               self.T)
        return proj

    def nearest(self, q, qd, qdd):
        """The nearest consistent frame to q, qdot, qddot (`KinematicSolver.nearest`)."""
        return self.solver.nearest(q, qd, qdd)

    def sensitivity(self, q, ind):
        """T = dq/dz at a consistent q, shape (n_coords, k): T[ind] = I, Phi_q T = 0."""
        return self.solver.sensitivity(self.solver.jacobian(q), ind)[0]

    # -- the filter ---------------------------------------------------------------------
    def start(self, q, tag=None, sd=(10.0, 100.0)):
        """
        (Re)start from one consistent configuration, at rest with broad priors.

        ``sd`` are the prior standard deviations of the markers' velocity (m/s) and
        acceleration (m/s^2).
        """
        ind = partition(self.solver.jacobian(q), self.model.angle_index, self.model.driver_index)
        self._adopt(ind, q)
        k = ind.size
        g = self.solver.marker_scales(self.T)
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

    def _predicted_covariance(self, h):
        """F P F^T + Q over h seconds (kept for the frame: the gate asks first, then `step`)."""
        F, Q = self._process(h)
        hit = self._pp_cache
        if hit is not None and hit[0] is self.P and hit[1] is F:
            return hit[2]
        Pp = F @ self.P @ F.T + Q
        self._pp_cache = (self.P, F, Pp)
        return Pp

    def predicted_marker_sd(self, h):
        """Standard deviation of each predicted marker position (m), shape (n_markers,)."""
        k = self.ind.size
        Pp = self._predicted_covariance(h)[:k, :k]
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
        F, _ = self._process(h)
        xp = F @ self.x
        Pp = self._predicted_covariance(h)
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
            # LAPACK's Cholesky and its solve, as scipy.linalg.cho_factor / cho_solve call
            # them (upper factor), without their wrappers' checks
            U, info = _potrf(S, lower=False, clean=False)
            if info == 0:
                K = _potrs(U, PHt.T, lower=False)[0].T
                # log N(y; 0, S), for the choice of the noise levels ('auto')
                loglik = -0.5 * (2.0 * np.log(np.diag(U)).sum()
                                 + y @ _potrs(U, y, lower=False)[0]
                                 + y.size * math.log(2.0 * math.pi))
            else:      # S not positive definite (cho_factor's LinAlgError)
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
        solver = self.solver
        self.ind = ind
        J = solver.jacobian(q)
        dep, rows = solver.blocks(ind, J)
        if T is None:
            T, lu = solver.sensitivity(J, ind)
        else:
            lu = solver.factor(J, dep, rows) if dep.size else None
        self.T = T
        self._t_size = np.abs(T).max()
        self._rcond0 = solver.rcond(lu, J, dep, rows) if lu is not None else 1.0
        self._q_per = self.process_noise / solver.marker_scales(self.T) ** 2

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
        new = partition(self.solver.jacobian(q), self.model.angle_index, self.model.driver_index)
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
